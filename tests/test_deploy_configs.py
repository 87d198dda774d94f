"""The shipped deploy configurations: jobqueue batch script offline, manifests that parse and agree."""

from pathlib import Path

import pytest
import yaml

from sweep.deploy import job_script, load_cluster_config
from sweep.errors import InputError
from tests.conftest import importorskip_unless_ci

DEPLOY = Path(__file__).resolve().parents[1] / "deploy"


def test_slurm_job_script_from_the_shipped_config():
    importorskip_unless_ci("dask_jobqueue")
    cfg = load_cluster_config(DEPLOY / "slurm" / "cluster.yaml")
    script = job_script(cfg)
    lines = script.splitlines()
    assert lines[0].startswith("#!/")
    for directive in ("#SBATCH -J sweep-worker", "#SBATCH -p normal", "#SBATCH -A myproject",
                      "#SBATCH -t 12:00:00", "#SBATCH --cpus-per-task=32", "#SBATCH --mem=60G"):
        assert directive in lines, (directive, script)
    worker = next(line for line in lines if "distributed.cli.dask_worker" in line)
    assert "--nthreads 1" in worker and "--nworkers 32" in worker
    assert "--lifetime 11h50m" in worker and "--lifetime-stagger 4m" in worker
    assert "export OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 MKL_NUM_THREADS=1" in lines


def test_worker_lifetime_is_under_the_walltime():
    cfg = load_cluster_config(DEPLOY / "slurm" / "cluster.yaml")
    h, m, s = map(int, cfg["options"]["walltime"].split(":"))
    args = cfg["options"]["worker_extra_args"]
    life = args[args.index("--lifetime") + 1]
    lh, lm = life.rstrip("m").split("h")
    assert int(lh) * 60 + int(lm) < h * 60 + m


def test_jobqueue_dask_config_matches_the_cluster_config():
    cfg = load_cluster_config(DEPLOY / "slurm" / "cluster.yaml")["options"]
    dcfg = yaml.safe_load((DEPLOY / "slurm" / "jobqueue.yaml").read_text())["jobqueue"]["slurm"]
    for key in ("queue", "account", "cores", "processes", "memory", "walltime"):
        assert dcfg[key] == cfg[key]
    assert dcfg["worker-extra-args"] == cfg["worker_extra_args"]


def test_allocation_script_runs_sweep_with_the_scheduler_file():
    text = (DEPLOY / "slurm" / "sweep-allocation.sbatch").read_text()
    assert "#SBATCH --time=" in text and "--cpus-per-task=1" in text
    assert "dask scheduler --scheduler-file" in text
    assert "dask worker --scheduler-file" in text and "--nthreads 1" in text and "--lifetime" in text
    assert 'sweep run "$SPEC" --scheduler "$ADDRESS"' in text and 'sweep resume "$2"' in text


def _containers(doc):
    found = []

    def walk(node):
        if isinstance(node, dict):
            if "containers" in node:
                found.extend(node["containers"])
            for v in node.values():
                walk(v)
        elif isinstance(node, list):
            for v in node:
                walk(v)

    walk(doc)
    return found


def test_kubernetes_manifests():
    cluster = yaml.safe_load((DEPLOY / "kubernetes" / "daskcluster.yaml").read_text())
    job = yaml.safe_load((DEPLOY / "kubernetes" / "daskjob.yaml").read_text())
    assert cluster["kind"] == "DaskCluster" and job["kind"] == "DaskJob"
    assert cluster["apiVersion"] == job["apiVersion"] == "kubernetes.dask.org/v1"
    images = {c["image"] for doc in (cluster, job) for c in _containers(doc)}
    assert images == {"sweep:0.1.0"}
    for doc in (cluster, job):
        for c in _containers(doc):
            if c["name"] == "worker":
                assert c["args"][:2] == ["dask", "worker"] and "--nthreads" in c["args"]
                assert {"name": "OMP_NUM_THREADS", "value": "1"} in c["env"]
            if c["name"] == "scheduler":
                assert c["args"] == ["dask", "scheduler"]
                assert {p["containerPort"] for p in c["ports"]} == {8786, 8787}
    runner = next(c for c in _containers(job) if c["name"] == "job")
    cmd = " ".join(runner["args"])
    assert '--scheduler "$DASK_SCHEDULER_ADDRESS"' in cmd and "sweep run /spec/spec.toml" in cmd
    assert "sweep resume /atlas/atlas.zarr" in cmd
    assert job["spec"]["cluster"]["spec"]["scheduler"]["service"]["selector"]["dask.org/cluster-name"] == \
        job["metadata"]["name"]
    pvc = yaml.safe_load((DEPLOY / "kubernetes" / "atlas-volume.yaml").read_text())
    assert pvc["spec"]["accessModes"] == ["ReadWriteMany"] and pvc["metadata"]["name"] == "sweep-atlas"


def test_compose_file():
    compose = yaml.safe_load((DEPLOY / "docker" / "compose.yaml").read_text())
    services = compose["services"]
    assert set(services) == {"scheduler", "worker", "driver"}
    assert all(s["image"] == "sweep:0.1.0" for s in services.values())
    assert all(p.startswith("127.0.0.1:") for p in services["scheduler"]["ports"])  # loopback only
    assert services["worker"]["command"][:3] == ["dask", "worker", "tcp://scheduler:8786"]
    assert services["driver"]["command"] == ["sweep", "run", "/specs/spec.toml", "--scheduler", "tcp://scheduler:8786"]
    assert "atlas:/atlas" in services["worker"]["volumes"] and "atlas:/atlas" in services["driver"]["volumes"]
    dockerfile = (DEPLOY / "docker" / "Dockerfile").read_text()
    assert "OMP_NUM_THREADS=1" in dockerfile and "pip install --no-cache-dir ." in dockerfile


def test_tls_config_requires_encryption():
    cfg = yaml.safe_load((DEPLOY / "tls" / "dask-tls.yaml").read_text())["distributed"]["comm"]
    assert cfg["require-encryption"] is True
    assert set(cfg["tls"]) == {"ca-file", "scheduler", "worker", "client"}


@pytest.mark.parametrize("text,message", [
    ("kind: nomad\n", "`kind` must be one of"),
    ("kind: slurm\njobs: 0\n", "`jobs` must be a positive integer"),
    ("kind: slurm\nbogus: 1\n", "unknown key"),
    ("kind: slurm\noptions: [1, 2]\n", "`options` must be a mapping"),
    ("- just\n- a list\n", "must hold a mapping"),
])
def test_bad_cluster_configs(tmp_path, text, message):
    p = tmp_path / "c.yaml"
    p.write_text(text)
    with pytest.raises(InputError, match=message.replace("`", ".")):
        load_cluster_config(p)
