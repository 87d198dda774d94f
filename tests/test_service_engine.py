"""The service's asynchronous driver on a real (in-process, asynchronous) dask cluster: a cancel stops
submitting and, past the cancel timeout, cancels the units in flight, which then never commit; an abort
returns at once; neither marks anything failed; a full run commits every unit. Through the API: a cancel
reaches ``cancelled`` while the units it abandons are still running, and they commit nothing afterwards.

The units in flight are held by a :class:`tests.unit_gate.UnitGate` (files, not a clock): the tests know
which units run, that none can finish behind their back, and when their threads have ended, and only then
assert that nothing was committed."""

from __future__ import annotations

import asyncio
import time

import numpy as np
import pytest

from sweep import store as st_store
from sweep.plan import DONE, FAILED, make_plan
from sweep.service.engine import drive
from sweep.spec import parse_spec
from tests.test_service_support import tiny_spec
from tests.unit_gate import UnitGate

pytestmark = [pytest.mark.cluster, pytest.mark.filterwarnings("ignore:Port .* is already in use:UserWarning")]


def gated_spec(path) -> dict:
    """8 units of 12 points (2 branches x 4 c1 blocks): each takes a moment; the gate holds them."""
    spec = tiny_spec(cells=10, c1={"start": 0.15, "stop": 0.75, "num": 8})
    spec["run"].update(c1_per_unit=2, store=str(path))
    return spec


async def _worker_state(client) -> tuple[int, int]:
    """(tasks whose thread still runs, cancelled ones included: dask cannot stop a running thread; tasks
    queued on the workers, waiting for a thread)."""
    def count(dask_worker) -> tuple[int, int]:
        queued = sum(1 for ts in dask_worker.state.tasks.values() if ts.state in ("ready", "constrained", "waiting",
                                                                                   "fetch", "flight"))
        return dask_worker.state.executing_count, queued

    per_worker = (await client.run(count)).values()
    return sum(e for e, _ in per_worker), sum(q for _, q in per_worker)


async def _until(predicate, what: str, timeout: float = 300):
    """Await an async predicate (an event on the cluster); the timeout is a guard only, never the gate."""
    t0 = time.monotonic()
    while not (value := await predicate()):
        if time.monotonic() - t0 > timeout:
            raise AssertionError(f"timed out waiting for {what}")
        await asyncio.sleep(0.05)
    return value


async def _quiet(client) -> bool:
    return await _worker_state(client) == (0, 0)


async def _with_client(body):
    from distributed import Client, LocalCluster

    async with LocalCluster(n_workers=1, threads_per_worker=2, processes=False, asynchronous=True,
                            dashboard_address=None) as cluster, Client(cluster, asynchronous=True) as client:
        return await body(client)


def _abandon(gate: UnitGate, plan, path, signal: str, cancel_timeout: float):
    """Start ``drive`` with every unit held, set ``stop`` or ``abort`` once both threads run a unit, and return
    (the outcome, the held units, what was started, finished and committed when it returned); then release the
    held units (by name: any other unit would stay held) and wait, by the gate's files, until their threads
    have ended and the workers are idle."""
    spec = parse_spec(gated_spec(path))

    async def body(client):
        events = {"stop": asyncio.Event(), "abort": asyncio.Event()}
        task = asyncio.create_task(drive(spec, path, client, stop=events["stop"], abort=events["abort"],
                                         cancel_timeout=cancel_timeout))
        held = await asyncio.to_thread(gate.wait_started, 2)  # both threads hold a unit; the rest wait for one
        events[signal].set()
        outcome = await task
        at_return = (set(gate.started()), gate.finished(), int((st_store.scan(plan, path).states == DONE).sum()))
        # nothing else may start once the threads are free: the abandoned units left the workers' queues
        await _until(lambda: _no_queue(client), "the cancelled units to leave the workers' queue")
        for name in held:
            gate.release(name)
        finished = await asyncio.to_thread(gate.wait_finished, held)
        await _until(lambda: _quiet(client), "the workers to be idle")
        return outcome, held, at_return, finished

    return asyncio.run(_with_client(body))


async def _no_queue(client) -> bool:
    return (await _worker_state(client))[1] == 0


def test_cancel_timeout_cancels_in_flight_units_which_never_commit(tmp_path, monkeypatch):
    gate = UnitGate(tmp_path / "gate")
    gate.install(monkeypatch)
    path = tmp_path / "atlas.zarr"
    plan = make_plan(parse_spec(gated_spec(path)))
    outcome, held, (started, finished_then, done_then), finished = _abandon(gate, plan, path, "stop", 0.2)
    assert outcome.kind == "stopped" and outcome.units_left == plan.n_units and outcome.units_computed == 0
    # it returned past the cancel timeout while the held units still ran: it did not wait for them
    assert started == held and len(held) == 2 and finished_then == {} and done_then == 0
    # their threads ran on once released, and ended; the run's lock was gone, so their commits were refused
    assert set(finished) == held and set(gate.started()) == held
    assert all(v.startswith("StaleRunError") for v in finished.values()), finished
    states = st_store.scan(plan, path).states
    assert not np.any(states == FAILED)
    assert int((states == DONE).sum()) == 0


def test_abort_returns_at_once_and_a_full_run_commits_everything(tmp_path, monkeypatch):
    gate = UnitGate(tmp_path / "gate")
    gate.install(monkeypatch)
    path = tmp_path / "atlas.zarr"
    spec = parse_spec(gated_spec(path))
    plan = make_plan(spec)
    # a cancel timeout far beyond the test: an abort does not wait for it, nor for the units
    first, held, (started, finished_then, done_then), finished = _abandon(gate, plan, path, "abort", 3600)
    assert first.kind == "lost" and started == held and finished_then == {} and done_then == 0
    assert set(finished) == held and set(gate.started()) == held
    assert all(v.startswith("StaleRunError") for v in finished.values()), finished
    assert int((st_store.scan(plan, path).states == DONE).sum()) == 0

    gate.release()  # every unit goes through now

    async def second_run(client):
        seen = []
        outcome = await drive(spec, path, client, stop=asyncio.Event(), abort=asyncio.Event(), cancel_timeout=60,
                              on_unit=lambda res, counts: seen.append((res.unit.name, counts["units_done"])))
        return outcome, seen

    second, seen = asyncio.run(_with_client(second_run))
    assert second.kind == "complete" and second.units_computed == len(seen) == plan.n_units
    assert [done for _, done in seen] == list(range(1, plan.n_units + 1))
    assert sorted(name for name, _ in seen) == sorted(u.name for u in plan.units())
    assert set(gate.finished().values()) == {"committed"}
    assert np.all(st_store.scan(plan, path).states == DONE)


@pytest.mark.slow  # a service and its embedded cluster: workers at nice 10 on a loaded machine
def test_cancel_through_the_api_does_not_wait_for_the_units(tmp_path):
    """A running campaign whose units are held in the embedded cluster's workers: POST .../cancel reaches
    ``cancelled`` (past ``--cancel-timeout``) while they are still held, not when they finish; released, they
    run to their end and commit nothing (the atlas's status chunks and the campaign's unit rows)."""
    from tests.test_service_support import Service, add_token, committed_units, events, wait_state

    state = tmp_path / "state"
    token = add_token(state, "alice")
    gate = UnitGate(tmp_path / "gate")
    spec = gated_spec("unused")
    del spec["run"]["store"]
    svc = Service(state, "--workers", "2", "--cancel-timeout", "0.5", env=gate.env())
    try:
        svc.start(timeout=300)  # the workers start at nice 10 on a loaded machine
        with svc.client(token) as c:
            r = c.post("/campaigns", json=spec)
            assert r.status_code == 201, r.text
            cid = r.json()["id"]
            held = gate.wait_started(2)  # one unit per worker, held there
            assert c.post(f"/campaigns/{cid}/cancel").status_code == 202
            camp = wait_state(c, cid, ("cancelled", "succeeded"), timeout=120)
            assert camp["state"] == "cancelled"
            assert gate.finished() == {}, "the cancel waited for the units"
            evs = events(c, cid)
            assert [e["data"]["state"] for e in evs if e["type"] == "state"] == ["running", "cancelling", "cancelled"]
            store = c.get(f"/campaigns/{cid}/atlas").json()["path"]
            for name in held:  # by name: a unit that started later (it cannot, it was cancelled) stays held
                gate.release(name)
            finished = gate.wait_finished(held)  # their threads have ended: no commit of theirs can come later
            assert all(v.startswith("StaleRunError") for v in finished.values()), finished
            assert committed_units(spec, store) == set()
            camp = c.get(f"/campaigns/{cid}").json()
            assert camp["state"] == "cancelled" and camp["progress"]["units_done"] == 0
            assert not [e for e in events(c, cid) if e["type"] == "unit"]
    finally:
        svc.stop()
