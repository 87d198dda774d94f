"""The process that computes `/summary` (sweep/service/summaries.py) dies, and nothing else does.

A summary runs in one process of its own, spawned by the service at the first summary. Here it is killed
(SIGKILL, found among the service's children) while a campaign of the same atlas is mid-run, one of its
units held in a worker by a :class:`tests.unit_gate.UnitGate`: the next summary gets 503 with
``Retry-After`` (or, if a new process is already up, the right answer); the one after it comes from a new
process and equals the summary before the kill; the service, its cluster and the campaign carry on (the
campaign ends in one run with the atlas bit for bit as computed in this process). When the service stops,
with SIGTERM or with SIGKILL, no summary process is left behind.
"""

from __future__ import annotations

import json
import os
import signal
from pathlib import Path

import psutil
import pytest

from sweep.spec import parse_spec, spec_hash
from tests.test_service_security_summary import write_template
from tests.test_service_support import (
    Service,
    add_token,
    assert_atlas_equal,
    reference_atlas,
    tiny_spec,
    unreachable_scheduler,
    wait_for,
    wait_state,
    wait_units,
)
from tests.unit_gate import UnitGate

pytestmark = pytest.mark.slow


def gated_spec() -> dict:
    """8 units of 6 points, one in flight at a time (plan order): the gate decides when each may go."""
    spec = tiny_spec(cells=10, c1={"start": 0.15, "stop": 0.75, "num": 4})
    spec["run"].update(c1_per_unit=1, window=1)
    return spec


def children_with(service_pid: int, marker: str) -> list[psutil.Process]:
    """The service's children with ``marker`` in their command line."""
    out = []
    for p in psutil.Process(service_pid).children():
        try:
            if any(marker in arg for arg in p.cmdline()):
                out.append(p)
        except psutil.Error:
            pass
    return out


def summary_processes(service_pid: int) -> list[psutil.Process]:
    """The children started by multiprocessing's spawn: the summary process (the cluster's processes are
    started otherwise, as ``python -c ... distributed.cli...``)."""
    return children_with(service_pid, "spawn_main")


def alive(p: psutil.Process) -> bool:
    try:
        return p.status() != psutil.STATUS_ZOMBIE
    except psutil.NoSuchProcess:
        return False


def rows_of(response) -> list[dict]:
    assert response.status_code == 200, (response.status_code, response.text[:300])
    return response.json()["rows"]


def in_this_process(store: Path) -> list[dict]:
    """The summary rows of the atlas computed here (not in the service), as the service serializes them."""
    from sweep.service.engine import summary_rows

    return json.loads(json.dumps(summary_rows(store, None), allow_nan=False))


def test_a_killed_summary_process_is_replaced_and_nothing_else_is_touched(tmp_path):
    state = tmp_path / "state"
    token = add_token(state, "alice")
    spec = gated_spec()
    store = state / "atlases" / f"{spec_hash(parse_spec(spec))}.zarr"
    gate = UnitGate(tmp_path / "gate", hold=600)
    svc = Service(state, "--workers", "1", env=gate.env())
    try:
        svc.start(timeout=300)
        with svc.client(token) as c:
            r = c.post("/campaigns", json=spec)
            assert r.status_code == 201, r.text
            cid = r.json()["id"]
            total = r.json()["progress"]["units_total"]
            # one unit through, the next one held in its worker: the atlas stands still, the campaign runs
            first = gate.wait(lambda: sorted(gate.started()), "the first unit to start")[0]
            gate.release(first)
            assert gate.wait_finished({first}, timeout=900)[first] == "committed"  # a cold numba cache compiles
            wait_units(c, cid, 1)
            held = gate.wait(lambda: gate.started() - {first}, "the second unit to start (and be held)")
            assert c.get(f"/campaigns/{cid}").json()["state"] == "running"

            assert not summary_processes(svc.proc.pid), "no summary process before the first summary"
            before = rows_of(c.get(f"/campaigns/{cid}/summary"))
            assert before == in_this_process(store)
            assert sum(row["computed"] for row in before) == 6  # the first unit's points
            [old] = summary_processes(svc.proc.pid)
            cluster = {p.pid for p in psutil.Process(svc.proc.pid).children(recursive=True)} - {old.pid}

            old.send_signal(signal.SIGKILL)
            old.wait(30)
            # a new atlas version (an event on the campaign, the atlas unchanged): the cached summary is not used
            assert c.patch(f"/campaigns/{cid}", json={"priority": 1}).status_code == 200
            r = c.get(f"/campaigns/{cid}/summary")
            if r.status_code == 503:  # the process died: said so, with when to come back
                assert r.headers["content-type"].startswith("application/problem+json"), r.headers
                assert int(r.headers["retry-after"]) >= 1, r.headers
                r = c.get(f"/campaigns/{cid}/summary")
            assert rows_of(r) == before, "the summary from the new process differs from the one before the kill"
            [new] = summary_processes(svc.proc.pid)
            assert new.pid != old.pid

            # nothing else was touched: the service, its cluster, the held campaign
            assert svc.proc.poll() is None
            assert c.get("/health").json()["scheduler"]["connected"]
            assert cluster <= {p.pid for p in psutil.Process(svc.proc.pid).children(recursive=True)}, \
                "a process of the embedded cluster died with the summary process"
            assert c.get(f"/campaigns/{cid}").json()["state"] == "running" and gate.started() - {first} == held
            gate.release()
            camp = wait_state(c, cid, ("succeeded", "failed"), timeout=600)
            assert camp["state"] == "succeeded", camp["message"]
            assert camp["runs"] == 1 and camp["progress"]["units_done"] == total
            after = rows_of(c.get(f"/campaigns/{cid}/summary"))
        assert_atlas_equal(store, reference_atlas(spec))
        assert after == in_this_process(store)
        assert sum(row["computed"] for row in after) == sum(row["points"] for row in after) == 48

        # the service stops (SIGTERM to it alone, not to its session): its summary process goes with it
        mp = children_with(svc.proc.pid, "multiprocessing")  # with its resource tracker
        assert new in mp
        os.kill(svc.proc.pid, signal.SIGTERM)
        svc.proc.wait(120)
        gone, alive = psutil.wait_procs(mp, timeout=30)
        assert not alive, f"left behind by the stopped service: {[p.cmdline() for p in alive]}"
    finally:
        svc.stop()


def test_a_service_killed_leaves_no_summary_process(tmp_path):
    """SIGKILL to the service alone: the summary process dies with it (it asked the kernel to)."""
    spec = tiny_spec(cells=9)
    with unreachable_scheduler() as scheduler:
        svc = Service(tmp_path / "state", "--scheduler", scheduler, "--max-running", "0")
        try:
            svc.start(connected=False, timeout=180)
            with svc.client() as c:  # open mode: no token exists
                r = c.post("/campaigns", json=spec)
                assert r.status_code == 201, r.text
                cid = r.json()["id"]
                store = Path(c.get(f"/campaigns/{cid}/atlas").json()["path"])
                write_template(spec, store)  # the atlas as the engine makes it before its first unit
                rows = rows_of(c.get(f"/campaigns/{cid}/summary"))
            assert rows == in_this_process(store) and all(row["computed"] == 0 for row in rows)
            [summary] = summary_processes(svc.proc.pid)
            os.kill(svc.proc.pid, signal.SIGKILL)
            svc.proc.wait(30)
            wait_for(lambda: alive(summary), lambda running: not running, 30)
        finally:
            svc.stop()
