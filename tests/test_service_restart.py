"""`kill -9` of the service mid-campaign, restart on the same state directory: the campaign resumes from its
atlas, only the missing units are computed, the atlas equals the reference, the events have no gaps; the
embedded scheduler and workers do not outlive the killed service. Killing the embedded scheduler: the
service starts a new cluster and the campaign finishes."""

from __future__ import annotations

import pytest

from sweep.spec import parse_spec, spec_hash
from tests.test_service_support import (
    Service,
    add_token,
    assert_atlas_equal,
    committed_units,
    events,
    reference_atlas,
    tiny_spec,
    wait_for,
    wait_state,
    wait_units,
)


def cluster_processes(state):
    """The embedded cluster's processes of the service on ``state`` (their command lines name its directory)."""
    import psutil

    marker = str(state / "cluster")
    out = []
    for p in psutil.process_iter(["cmdline"]):
        if any(marker in arg for arg in p.info["cmdline"] or ()):
            out.append(p)
    return out


def alive(procs) -> list:
    import psutil

    left = []
    for p in procs:
        try:
            if p.is_running() and p.status() != psutil.STATUS_ZOMBIE:
                left.append(p)
        except psutil.NoSuchProcess:
            pass
    return left

pytestmark = [pytest.mark.slow, pytest.mark.cluster]


def slow_spec() -> dict:
    spec = tiny_spec(cells=10, c1={"start": 0.15, "stop": 0.75, "num": 12},
                     omega={"start": -0.1, "stop": 0.6, "num": 20})
    spec["run"].update(c1_per_unit=1, window=1)  # 24 units, one in flight: a run of several seconds
    return spec


def test_kill9_mid_campaign_resumes_only_missing_units(tmp_path):
    state = tmp_path / "state"
    token = add_token(state, "alice")
    spec = slow_spec()
    store = state / "atlases" / f"{spec_hash(parse_spec(spec))}.zarr"
    svc = Service(state, "--workers", "2")
    try:
        svc.start()
        with svc.client(token) as c:
            r = c.post("/campaigns", json=spec)
            assert r.status_code == 201, r.text
            cid = r.json()["id"]
            total = r.json()["progress"]["units_total"]
            wait_units(c, cid, 4)
        cluster = cluster_processes(state)
        assert len(cluster) >= 2, "the embedded scheduler and workers run in processes of their own"
        svc.kill9()
        wait_for(lambda: alive(cluster), lambda left: not left, 30)  # the cluster does not outlive the service
        # (a unit in flight may still have committed as its worker stopped: the lock was still its run's)
        done_at_kill = committed_units(spec, store)
        assert 4 <= len(done_at_kill) < total, "kill the service mid-campaign"

        svc.start()
        with svc.client(token) as c:
            camp = wait_state(c, cid, "succeeded", timeout=180)
            evs = events(c, cid)
        assert [e["seq"] for e in evs] == list(range(1, camp["seq"] + 1)), "the event sequence has a gap"
        requeued = [e for e in evs if e["type"] == "state" and e["data"]["state"] == "queued"]
        assert len(requeued) == 1 and "restarted" in requeued[0]["data"]["reason"]
        after = [e for e in evs if e["seq"] > requeued[0]["seq"]]
        progress = next(e for e in after if e["type"] == "progress")
        assert progress["data"]["units_done"] == len(done_at_kill)  # the atlas is the truth about progress
        computed = [e["data"]["unit"] for e in after if e["type"] == "unit"]
        assert len(computed) == len(set(computed)) == total - len(done_at_kill)
        assert not set(computed) & done_at_kill, "a committed unit was computed again"
        assert camp["runs"] == 2 and camp["progress"]["units_done"] == total
        assert_atlas_equal(store, reference_atlas(spec))
    finally:
        svc.stop()


def test_a_dead_embedded_scheduler_is_started_again(tmp_path):
    import os
    import signal

    state = tmp_path / "state"
    token = add_token(state, "alice")
    spec = slow_spec()
    store = state / "atlases" / f"{spec_hash(parse_spec(spec))}.zarr"
    svc = Service(state, "--workers", "2")
    try:
        svc.start()
        with svc.client(token) as c:
            cid = c.post("/campaigns", json=spec).json()["id"]
            wait_units(c, cid, 3)
            scheduler = [p for p in cluster_processes(state) if "dask_scheduler" in " ".join(p.cmdline())]
            assert len(scheduler) == 1
            os.kill(scheduler[0].pid, signal.SIGKILL)
            camp = wait_state(c, cid, "succeeded", timeout=240)
            evs = events(c, cid)
            health = c.get("/health").json()
        states = [e["data"]["state"] for e in evs if e["type"] == "state"]
        assert states == ["running", "queued", "running", "succeeded"], states
        assert health["status"] == "ok" and health["scheduler"]["reconnects"] >= 2
        assert "embedded dask cluster died" in svc.log()
        assert camp["progress"]["units_failed"] == 0
        assert_atlas_equal(store, reference_atlas(spec))
    finally:
        svc.stop()
    assert not alive(cluster_processes(state))
