"""`sweep run --cluster CONFIG` (a deploy config started and closed by the run), the TLS config file,
and a reused task key still held by a task of an earlier run (resubmitted, never committed as failed)."""

from __future__ import annotations

import pytest

from tests.conftest import run_sweep, spec_dict, write_spec

pytestmark = [pytest.mark.cluster]

TINY = {"omega": {"start": 0.0, "stop": 0.4, "num": 6}, "c1": [0.3, 0.5], "branch": [1]}


def test_run_with_a_local_cluster_config(tmp_path):
    import sweep
    from tests.conftest import assert_atlas_equal, reference_atlas

    spec = spec_dict(tmp_path / "atlas.zarr", **TINY)
    spec["run"]["c1_per_unit"] = 1
    spec_file = write_spec(tmp_path / "spec.json", spec)
    cfg = tmp_path / "cluster.yaml"
    cfg.write_text("kind: local\nworkers: 2\noptions: {dashboard_address: null}\n")
    r = run_sweep("run", str(spec_file), "--cluster", str(cfg), "--no-progress")
    assert r.returncode == 0, r.stderr
    assert "cluster: local (LocalCluster)" in r.stderr and "done: 2 units computed" in r.stderr
    assert_atlas_equal(sweep.open_atlas(tmp_path / "atlas.zarr").load(), reference_atlas(spec))


@pytest.mark.parametrize("extra,message", [
    (["--cluster", "{cfg}", "--workers", "2"], "not allowed with argument"),
    (["--cluster", "{bad}"], "`kind` must be one of"),
    (["--cluster", "{missing}"], "must name a config file"),
    (["--tls-config", "{cfg}"], "applies to `--scheduler tls://...` only"),
    (["--scheduler", "tls://127.0.0.1:1", "--tls-config", "{cfg}"], "no `distributed.comm.tls` section"),
])
def test_bad_cluster_and_tls_options_are_one_line_and_touch_nothing(tmp_path, extra, message):
    spec_file = write_spec(tmp_path / "spec.json", spec_dict(tmp_path / "atlas.zarr", **TINY))
    (tmp_path / "cluster.yaml").write_text("kind: local\n")
    (tmp_path / "bad.yaml").write_text("kind: nomad\n")
    paths = {"cfg": tmp_path / "cluster.yaml", "bad": tmp_path / "bad.yaml", "missing": tmp_path / "nope.yaml"}
    r = run_sweep("run", str(spec_file), *[a.format(**paths) for a in extra], "--no-progress")
    assert r.returncode == 2, r.stderr
    assert r.stderr.count("\n") == 1 and message in r.stderr, r.stderr
    assert not (tmp_path / "atlas.zarr").exists()


def test_tls_config_paths_are_relative_to_the_file(tmp_path):
    from sweep.deploy import load_tls_config
    from sweep.errors import InputError

    for name in ("ca.pem", "sweep.pem", "sweep.key"):
        (tmp_path / name).write_text("-")
    shipped = __import__("pathlib").Path(__file__).resolve().parents[1] / "deploy" / "tls" / "dask-tls.yaml"
    (tmp_path / "dask-tls.yaml").write_text(shipped.read_text())
    cfg = load_tls_config(tmp_path / "dask-tls.yaml")
    assert cfg["distributed.comm.require-encryption"] is True
    assert cfg["distributed.comm.tls.ca-file"] == str((tmp_path / "ca.pem").resolve())
    assert cfg["distributed.comm.tls.client.key"] == str((tmp_path / "sweep.key").resolve())
    (tmp_path / "sweep.key").unlink()
    with pytest.raises(InputError, match="names no file"):
        load_tls_config(tmp_path / "dask-tls.yaml")


def _until_released(event: str, value: str) -> str:
    """An earlier run's task that holds its key until the test releases it (an event, not a sleep)."""
    from distributed import Event

    Event(event).wait()
    return value


def test_a_key_held_by_an_earlier_runs_task_is_resubmitted_not_committed_failed(tmp_path):
    """The earlier run's task (same deterministic key) is still running when the new run submits the unit:
    it is held (a dask Event) until the new run's future for that key exists, then released."""
    import threading

    from distributed import Client, Event, LocalCluster

    from sweep import store as st_store
    from sweep.plan import DONE
    from sweep.runner import Campaign, run_unit
    from sweep.spec import parse_spec
    from workers import status as st

    spec = parse_spec(spec_dict(tmp_path / "atlas.zarr", **TINY))
    said: list[str] = []
    with LocalCluster(n_workers=1, threads_per_worker=2, processes=False, dashboard_address=":0") as cluster, \
            Client(cluster) as client:
        release = Event("earlier-run-release", client=client)
        campaign = Campaign(spec, progress=False, say=said.append).prepare()
        try:
            (unit,) = campaign.pending
            _, store, _, params, _ = campaign.task_args(unit)
            key = campaign.plan.key(unit)
            earlier_run = client.submit(_until_released, "earlier-run-release", "an-earlier-run", pure=False)
            held = client.submit(run_unit, store, unit, params, earlier_run, key=key, retries=0)
            met = threading.Event()

            def release_when_the_new_run_holds_the_key():
                # the new run's submission is a second future on the same key of this client
                while not met.wait(0.01):
                    if client.refcount.get(key, 0) >= 2:
                        met.set()
                release.set()

            releaser = threading.Thread(target=release_when_the_new_run_holds_the_key, daemon=True)
            releaser.start()
            result = campaign.run(client)
            assert met.is_set(), "the new run never submitted under the held key"
            assert held.status == "error"  # the earlier run's task ran, and did not commit
        finally:
            met.set()
            release.set()
            campaign.close()
    assert any("resubmitted under a fresh key" in m for m in said), said
    assert result.units_computed == 1 and result.units_failed == 0 and result.units_lost == 0
    scan = st_store.scan(campaign.plan, campaign.path)
    assert scan.count(DONE) == 1
    assert not (scan.status == st.FAILED).any()


def test_arun_counts_the_threads_of_an_asynchronous_client(tmp_path):
    import asyncio

    from distributed import Client, LocalCluster

    from sweep.runner import Campaign
    from sweep.spec import parse_spec

    spec = parse_spec(spec_dict(tmp_path / "atlas.zarr", **TINY))

    async def main():
        async with LocalCluster(n_workers=3, threads_per_worker=1, processes=False, dashboard_address=":0",
                                asynchronous=True) as cluster, Client(cluster, asynchronous=True) as client:
            campaign = await asyncio.to_thread(Campaign(spec, progress=False, say=None).prepare)
            try:
                return campaign, await campaign.arun(client)
            finally:
                await asyncio.to_thread(campaign.close)

    campaign, result = asyncio.run(main())
    assert result.threads == 3 and campaign.window(result.threads) == 8
    assert result.units_computed == 1
