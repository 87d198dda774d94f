"""An atlas in object storage: a real S3-compatible server (moto) on 127.0.0.1, a real SIGKILL of the driver.

The campaign runs into ``s3://BUCKET/atlas.zarr`` with the credentials and the endpoint only in the
standard environment (AWS_ACCESS_KEY_ID, AWS_SECRET_ACCESS_KEY, AWS_ENDPOINT_URL), is killed after some
units committed, resumes, and equals value for value the same spec run into a local path; status, show,
verify and plot read it; a lock of another host is refused until ``--break-lock``; without s3fs the
command says so in one line and writes nothing.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import urllib.request

import numpy as np
import pytest

from tests.conftest import (
    advance_until,
    child_env,
    importorskip_unless_ci,
    kill_tree,
    run_sweep,
    spec_dict,
    sweep_cmd,
    wait_for,
    write_spec,
)

pytestmark = [pytest.mark.cluster, pytest.mark.slow]

importorskip_unless_ci("s3fs")
importorskip_unless_ci("moto")

SECRET = "sweep-test-secret-9f3c"
BUCKET = "sweep-atlases"


def long_spec(store) -> dict:
    """24 units of about 0.1 s each (plus their S3 writes): long enough to kill the driver mid-way."""
    return spec_dict(store, omega={"start": -0.1, "stop": 0.6, "num": 60},
                     c1={"start": 0.1, "stop": 0.85, "num": 12}, h=[0.05, 0.07])


@pytest.fixture(scope="module")
def s3(tmp_path_factory):
    """moto's S3 server on 127.0.0.1, a bucket, and its settings in os.environ (children inherit).

    The server binds port 0 and the port it got is read from its log (werkzeug's "Running on http://HOST:PORT"):
    no probe-then-bind race with other processes."""
    log_path = tmp_path_factory.mktemp("moto") / "moto.log"
    log = open(log_path, "w")
    server = subprocess.Popen([sys.executable, "-m", "moto.server", "-H", "127.0.0.1", "-p", "0"],
                              stdout=log, stderr=subprocess.STDOUT, start_new_session=True)

    def bound():
        found = re.search(r"Running on http://127\.0\.0\.1:(\d+)", log_path.read_text())
        return found.group(1) if found else server.poll() is not None  # dead: stop waiting, fail below

    port = wait_for(bound, timeout=60, interval=0.1, what="moto server's port")
    assert server.poll() is None, f"moto server did not start:\n{log_path.read_text()}"
    endpoint = f"http://127.0.0.1:{port}"

    def up():
        try:
            urllib.request.urlopen(endpoint, timeout=1)
            return True
        except OSError:
            return server.poll() is not None  # dead: stop waiting, fail below

    wait_for(up, timeout=60, interval=0.2, what="moto server")
    assert server.poll() is None, "moto server did not start"
    settings = {"AWS_ACCESS_KEY_ID": "sweep-test-key", "AWS_SECRET_ACCESS_KEY": SECRET,
                "AWS_ENDPOINT_URL": endpoint, "AWS_DEFAULT_REGION": "us-east-1"}
    saved = {k: os.environ.get(k) for k in settings}
    os.environ.update(settings)
    import s3fs

    # fsspec keeps one S3FileSystem per argument set in each process, and the endpoint comes from os.environ at
    # construction: an instance left by another module's server (a port now dead) would be reused here
    s3fs.S3FileSystem.clear_instance_cache()
    fs = s3fs.S3FileSystem(skip_instance_cache=True)
    fs.mkdir(BUCKET)
    try:
        yield fs
    finally:
        s3fs.S3FileSystem.clear_instance_cache()
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
        kill_tree(server)
        log.close()


def _objects(fs, prefix: str) -> list[str]:
    fs.invalidate_cache()
    try:
        return fs.find(prefix)
    except FileNotFoundError:
        return []


@pytest.fixture(scope="module")
def killed_and_resumed(s3, tmp_path_factory):
    """The campaign into S3, SIGKILLed after >= 3 committed units, then `sweep resume`; and the local run."""
    from sweep import store as st_store
    from sweep.plan import DONE, PENDING, make_plan
    from sweep.spec import parse_spec

    tmp = tmp_path_factory.mktemp("s3run")
    url = f"s3://{BUCKET}/atlas.zarr"
    spec = long_spec(url)
    plan = make_plan(parse_spec(spec))
    spec_file = write_spec(tmp / "spec.json", spec)

    def done() -> int:
        try:
            return st_store.scan(plan, url).count(DONE)
        except Exception:  # the template is not there yet
            return 0

    driver = subprocess.Popen(sweep_cmd("run", str(spec_file), "--workers", "2", "--dashboard", "none",
                                        "--no-progress"), env=child_env(), stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        advance_until(driver, lambda: done() >= 3, "3 committed units in S3")  # returns with the session frozen
        os.killpg(driver.pid, signal.SIGKILL)
        driver.wait(timeout=10)
    finally:
        kill_tree(driver)
    scan = st_store.scan(plan, url)
    before = {"done": scan.count(DONE), "pending": scan.count(PENDING),
              "lock": st_store.read_lock(url)}
    resumed = run_sweep("resume", url, "--workers", "2", "--dashboard", "none", "--no-progress")
    local_spec = spec_dict(tmp / "local.zarr", **{k: spec["grid"][k] for k in ("omega", "c1", "h")})
    local = run_sweep("run", str(write_spec(tmp / "local.json", local_spec)), "--workers", "2", "--dashboard",
                      "none", "--no-progress")
    return {"url": url, "plan": plan, "before": before, "resumed": resumed, "local": local,
            "local_path": tmp / "local.zarr", "tmp": tmp}


def test_killed_campaign_in_s3_resumes_and_equals_a_local_run(s3, killed_and_resumed):
    import sweep
    from sweep import store as st_store
    from sweep.plan import DONE

    r = killed_and_resumed
    plan, before = r["plan"], r["before"]
    assert before["done"] >= 3 and before["pending"] >= 1, f"the kill came too late to test a resume: {before}"
    assert before["lock"].get("host") and before["lock"].get("run_id"), "the dead driver's lock object"
    assert r["resumed"].returncode == 0, r["resumed"].stderr
    err = r["resumed"].stderr
    assert "stale lock" in err and "no longer exists" in err
    assert f"{before['done']} of {plan.n_units} units done, {before['pending']} to compute" in err
    assert r["local"].returncode == 0, r["local"].stderr
    assert st_store.scan(plan, r["url"]).count(DONE) == plan.n_units
    assert not st_store.read_lock(r["url"])  # released
    remote = sweep.open_atlas(r["url"]).load()
    local = sweep.open_atlas(r["local_path"]).load()
    for name in local.data_vars:
        np.testing.assert_array_equal(remote[name].values, local[name].values, err_msg=name)
    for name in local.coords:
        np.testing.assert_array_equal(remote[name].values, local[name].values, err_msg=name)
    assert remote.attrs["sweep_spec_hash"] == local.attrs["sweep_spec_hash"]
    assert json.loads(remote.attrs["sweep_spec"])["run"]["store"] == r["url"]
    # no secret and no endpoint anywhere in the atlas's metadata or our own objects
    for key in ("zarr.json", st_store.PROGRESS_NAME):
        text = s3.cat_file(f"{BUCKET}/atlas.zarr/{key}").decode()
        assert SECRET not in text and os.environ["AWS_ENDPOINT_URL"] not in text, key
    assert not [p for p in _objects(s3, f"{BUCKET}/atlas.zarr") if p.endswith(".partial")]


def test_status_show_verify_and_plot_read_the_s3_atlas(s3, killed_and_resumed):
    r = killed_and_resumed
    url, plan = r["url"], r["plan"]
    status = run_sweep("status", url, "--json")
    assert status.returncode == 0, status.stderr
    rep = json.loads(status.stdout)
    assert rep["store"] == url and rep["units"]["done"] == plan.n_units and rep["units"]["pending"] == 0
    assert rep["runs"] == 2 and rep["running"] is None
    show = run_sweep("show", url, "--json")
    local = run_sweep("show", str(r["local_path"]), "--json")
    assert show.returncode == 0, show.stderr
    assert json.loads(show.stdout) == json.loads(local.stdout)
    verify = run_sweep("verify", url)
    assert verify.returncode == 0 and verify.stdout.startswith("ok:"), verify.stdout + verify.stderr
    png = r["tmp"] / "heat.png"
    plot = run_sweep("plot", url, "--kind", "heatmap", "--branch", "1", "--h", "0.05", "-o", str(png))
    assert plot.returncode == 0, plot.stderr
    assert png.stat().st_size > 1000


def test_a_lock_of_another_host_is_refused_until_break_lock(s3, killed_and_resumed):
    from sweep import store as st_store

    url = killed_and_resumed["url"]
    foreign = {"pid": 4242, "host": "node-17.elsewhere", "run_id": "foreign", "since": "2026-01-01T00:00:00+00:00",
               "time": 0}
    s3.pipe_file(f"{BUCKET}/atlas.zarr/{st_store.LOCK_NAME}", json.dumps(foreign).encode())
    refused = run_sweep("resume", url, "--workers", "1", "--dashboard", "none", "--no-progress")
    assert refused.returncode == 1
    lines = [line for line in refused.stderr.strip().splitlines() if line.startswith("error:")]
    assert len(lines) == 1 and "node-17.elsewhere" in lines[0] and "--break-lock" in lines[0], refused.stderr
    assert "Traceback" not in refused.stderr
    assert st_store.read_lock(url)["run_id"] == "foreign"  # untouched
    broken = run_sweep("resume", url, "--workers", "1", "--dashboard", "none", "--no-progress", "--break-lock")
    assert broken.returncode == 0, broken.stderr
    assert "broken on request" in broken.stderr and "nothing to compute" in broken.stderr
    assert not st_store.read_lock(url)


def test_without_s3fs_one_line_and_nothing_written(s3, tmp_path):
    spec_file = write_spec(tmp_path / "spec.json", spec_dict(f"s3://{BUCKET}/never.zarr"))
    code = ("import sys; sys.modules['s3fs'] = None; from sweep.cli import main; "
            "sys.exit(main(sys.argv[1:]))")
    for args in (["run", str(spec_file), "--workers", "1"], ["status", f"s3://{BUCKET}/atlas.zarr"]):
        r = subprocess.run([sys.executable, "-c", code, *args], env=child_env(), capture_output=True, text=True,
                           timeout=120)
        assert r.returncode == 1, r.stderr
        assert r.stderr.strip().count("\n") == 0 and "pip install s3fs" in r.stderr, r.stderr
    assert _objects(s3, f"{BUCKET}/never.zarr") == []


def test_bad_store_urls_are_one_line(s3, tmp_path):
    spec_file = write_spec(tmp_path / "spec.json", spec_dict("nosuchproto://x/atlas.zarr"))
    r = run_sweep("run", str(spec_file), "--workers", "1")
    assert r.returncode == 2 and r.stderr.startswith("error: `run.store`") and "Traceback" not in r.stderr, r.stderr
    r = run_sweep("status", f"s3://{BUCKET}/missing.zarr")
    assert r.returncode == 2 and "no atlas at" in r.stderr, r.stderr
    spec_file = write_spec(tmp_path / "nobucket.json", spec_dict("s3://no-such-bucket-here/atlas.zarr"))
    r = run_sweep("run", str(spec_file), "--workers", "1", "--no-progress")
    assert r.returncode == 1 and "Traceback" not in r.stderr and "no-such-bucket-here" in r.stderr, r.stderr


def test_the_s3_lock_is_exclusive(s3):
    from sweep import store as st_store
    from sweep.errors import StoreError
    from sweep.storage import Location

    url = f"s3://{BUCKET}/lock-only.zarr"
    with st_store.StoreLock(url) as lock:
        info = st_store.read_lock(url)
        assert info["run_id"] == lock.run_id and {"host", "pid", "since", "time"} <= set(info)
        with pytest.raises(StoreError, match="being written by another run"):
            st_store.StoreLock(url).acquire()
        # two creators that both saw no lock: the conditional PUT lets only the first one in
        loc = Location(url)
        loc.exists = lambda rel="": False
        assert loc.create(st_store.LOCK_NAME, "{}") is False
        assert st_store.read_lock(url)["run_id"] == lock.run_id
    assert not st_store.read_lock(url)
