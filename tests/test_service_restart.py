"""`kill -9` of the service mid-campaign, restart on the same state directory: the campaign resumes from its
atlas, only the missing units are computed, the atlas equals the reference, the events have no gaps; the
embedded scheduler and workers do not outlive the killed service. Killing the embedded scheduler: the
service starts a new cluster and the campaign finishes.

"Mid-campaign" is made certain, not likely: a :class:`tests.unit_gate.UnitGate` holds every unit in its
worker; the tests let a few through, one at a time, and kill while the next one is held, so the campaign
can neither finish nor commit one unit more before the kill, however loaded the machine."""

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
)
from tests.unit_gate import UnitGate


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


# the guards below (and this timeout) are generous: at nice 10 on a loaded machine, a fresh worker took minutes
# for its first unit; they catch a hang, they are never the gate
pytestmark = [pytest.mark.slow, pytest.mark.cluster, pytest.mark.timeout(1800)]


def slow_spec() -> dict:
    spec = tiny_spec(cells=10, c1={"start": 0.15, "stop": 0.75, "num": 12},
                     omega={"start": -0.1, "stop": 0.6, "num": 20})
    spec["run"].update(c1_per_unit=1, window=1)  # 24 units, one in flight: a run of several seconds
    return spec


def gated_spec() -> dict:
    """12 units of 10 points, one in flight at a time (in plan order); the gate decides when each may go."""
    spec = tiny_spec(cells=10, c1={"start": 0.15, "stop": 0.75, "num": 6},
                     omega={"start": -0.1, "stop": 0.6, "num": 10})
    spec["run"].update(c1_per_unit=1, window=1)
    return spec


def let_through(gate: UnitGate, n: int) -> list[str]:
    """Release the units one at a time as they start until ``n`` have committed; return once the next one has
    started, held (``window`` 1: the only unit in flight). Returns the names of the ``n`` committed units."""
    done: list[str] = []
    while len(done) < n:
        name = gate.wait(lambda: sorted(gate.started() - set(done)), f"unit {len(done) + 1} to start")[0]
        gate.release(name)
        outcome = gate.wait_finished({name})[name]
        assert outcome == "committed", (name, outcome)
        done.append(name)
    gate.wait(lambda: gate.started() - set(done), f"unit {n + 1} to start (and be held)")
    return done


def test_kill9_mid_campaign_resumes_only_missing_units(tmp_path):
    state = tmp_path / "state"
    token = add_token(state, "alice")
    spec = gated_spec()
    store = state / "atlases" / f"{spec_hash(parse_spec(spec))}.zarr"
    gate = UnitGate(tmp_path / "gate")
    svc = Service(state, "--workers", "2", env=gate.env())
    try:
        svc.start(timeout=300)  # workers at nice 10 on a loaded machine
        with svc.client(token) as c:
            r = c.post("/campaigns", json=spec)
            assert r.status_code == 201, r.text
            cid = r.json()["id"]
            total = r.json()["progress"]["units_total"]
        released = let_through(gate, 4)
        cluster = cluster_processes(state)
        assert len(cluster) >= 2, "the embedded scheduler and workers run in processes of their own"
        svc.kill9()  # the fifth unit is held in its worker: it cannot commit
        wait_for(lambda: alive(cluster), lambda left: not left, 90)  # the cluster does not outlive the service
        done_at_kill = committed_units(spec, store)
        assert done_at_kill == set(released) and len(released) == 4 < total

        gate.release()  # every unit from now on: the restarted service computes the rest
        svc.start(timeout=300)
        with svc.client(token) as c:
            camp = wait_state(c, cid, "succeeded", timeout=900)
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
    spec = gated_spec()
    store = state / "atlases" / f"{spec_hash(parse_spec(spec))}.zarr"
    gate = UnitGate(tmp_path / "gate")
    svc = Service(state, "--workers", "2", env=gate.env())
    try:
        svc.start(timeout=300)
        with svc.client(token) as c:
            cid = c.post("/campaigns", json=spec).json()["id"]
            let_through(gate, 3)  # and the fourth is held: the campaign is running when its scheduler dies
            scheduler = [p for p in cluster_processes(state) if "dask_scheduler" in " ".join(p.cmdline())]
            assert len(scheduler) == 1
            os.kill(scheduler[0].pid, signal.SIGKILL)
            gate.release()
            camp = wait_state(c, cid, "succeeded", timeout=900)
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
