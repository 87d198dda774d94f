"""The service's asynchronous driver on a real (in-process, asynchronous) dask cluster: a cancel stops
submitting and, past the cancel timeout, cancels the units in flight, which then never commit; an abort
returns at once; neither marks anything failed; a full run commits every unit. Through the API: a cancel of
units that run far longer than `--cancel-timeout` ends within the timeout."""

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

pytestmark = [pytest.mark.cluster, pytest.mark.filterwarnings("ignore:Port .* is already in use:UserWarning")]


def slow_spec(path) -> dict:
    spec = tiny_spec(cells=40, c1={"start": 0.15, "stop": 0.75, "num": 8}, omega={"start": -0.1, "stop": 0.6,
                                                                                  "num": 20})
    spec["run"].update(c1_per_unit=4, store=str(path))  # 4 units of about a second each
    return spec


def long_spec(path, cells: int = 40) -> dict:
    """2 units of 160 points (79 sites by default, a few seconds each): far longer than a 0.2 s cancel timeout."""
    spec = tiny_spec(cells=cells, c1={"start": 0.15, "stop": 0.75, "num": 8}, omega={"start": -0.1, "stop": 0.6,
                                                                                   "num": 40}, branch=-1)
    spec["run"].update(c1_per_unit=4, store=str(path))
    return spec


def _executing_count(dask_worker) -> int:
    """Tasks whose thread still runs on this worker, cancelled ones included (dask cannot stop a running task)."""
    return dask_worker.state.executing_count


async def _executing(client) -> int:
    return sum((await client.run(_executing_count)).values())


async def _until(predicate, what: str, timeout: float = 600):
    """Await an async predicate (an event on the cluster); the timeout is a guard only, never the gate."""
    t0 = time.monotonic()
    while not (value := await predicate()):
        if time.monotonic() - t0 > timeout:
            raise AssertionError(f"timed out waiting for {what}")
        await asyncio.sleep(0.1)
    return value


async def _with_client(body):
    from distributed import Client, LocalCluster

    async with LocalCluster(n_workers=1, threads_per_worker=2, processes=False, asynchronous=True,
                            dashboard_address=None) as cluster, Client(cluster, asynchronous=True) as client:
        return await body(client)


def test_cancel_timeout_cancels_in_flight_units_which_never_commit(tmp_path):
    path = tmp_path / "atlas.zarr"
    spec = parse_spec(long_spec(path))
    plan = make_plan(spec)

    async def body(client):
        stop, abort = asyncio.Event(), asyncio.Event()
        prepared = asyncio.Event()
        task = asyncio.create_task(drive(spec, path, client, stop=stop, abort=abort, cancel_timeout=0.2,
                                         on_prepared=lambda counts: prepared.set()))
        await asyncio.wait_for(prepared.wait(), 60)
        await _until(lambda: _executing(client), "a unit in flight")
        stop.set()
        outcome = await task
        # returned past the cancel timeout while the cancelled units still run: it did not wait for them
        running_at_return = await _executing(client)
        at_return = int((st_store.scan(plan, path).states == DONE).sum())
        # the cancelled tasks' threads run on: once they are all done, they must not have committed
        await _until(lambda: _zero(client), "the abandoned units' threads to finish")
        return outcome, running_at_return, at_return

    outcome, running_at_return, at_return = asyncio.run(_with_client(body))
    assert outcome.kind == "stopped" and outcome.units_left > 0
    assert running_at_return > 0
    states = st_store.scan(plan, path).states
    assert not np.any(states == FAILED)
    assert int((states == DONE).sum()) == at_return == outcome.units_computed == 0


async def _zero(client) -> bool:
    return await _executing(client) == 0


@pytest.mark.slow  # units of ~15 s each
def test_abort_returns_at_once_and_a_full_run_commits_everything(tmp_path):
    path = tmp_path / "atlas.zarr"
    spec = parse_spec(slow_spec(path))
    plan = make_plan(spec)

    async def body(client):
        stop, abort = asyncio.Event(), asyncio.Event()
        prepared = asyncio.Event()
        task = asyncio.create_task(drive(spec, path, client, stop=stop, abort=abort, cancel_timeout=60,
                                         on_prepared=lambda counts: prepared.set()))
        await asyncio.wait_for(prepared.wait(), 60)
        await _until(lambda: _executing(client), "a unit in flight")
        abort.set()
        first = await task
        done_at_abort = int((st_store.scan(plan, path).states == DONE).sum())
        await _until(lambda: _zero(client), "the abandoned units' threads to finish")  # (they cannot commit)
        assert int((st_store.scan(plan, path).states == DONE).sum()) == done_at_abort
        seen = []
        second = await drive(spec, path, client, stop=asyncio.Event(), abort=asyncio.Event(), cancel_timeout=60,
                             on_unit=lambda res, counts: seen.append((res.unit.name, counts["units_done"])))
        return first, done_at_abort, second, seen

    first, done_at_abort, second, seen = asyncio.run(_with_client(body))
    assert first.kind == "lost" and done_at_abort < plan.n_units  # it returned without waiting for the run
    assert second.kind == "complete" and second.units_computed == len(seen)
    assert [done for _, done in seen] == list(range(plan.n_units - len(seen) + 1, plan.n_units + 1))
    assert np.all(st_store.scan(plan, path).states == DONE)


@pytest.mark.slow  # units of ~15 s each
def test_cancel_through_the_api_is_bounded_by_the_cancel_timeout(tmp_path):
    """A running campaign whose units take far longer than ``--cancel-timeout``: POST .../cancel reaches
    ``cancelled`` within the timeout (plus bookkeeping), not when the units would have finished, and the
    abandoned units commit nothing afterwards."""
    from tests.test_service_support import Service, add_token, committed_units, events, wait_state

    state = tmp_path / "state"
    token = add_token(state, "alice")
    timeout = 2.0
    spec = tiny_spec(cells=240, c1={"start": 0.15, "stop": 0.75, "num": 8}, omega={"start": -0.1, "stop": 0.6,
                                                                                   "num": 40}, branch=-1)
    spec["run"]["c1_per_unit"] = 4  # 2 units of 160 points at 479 sites: far longer than the timeout
    svc = Service(state, "--workers", "2", "--cancel-timeout", str(timeout))
    try:
        svc.start()
        with svc.client(token) as c:
            r = c.post("/campaigns", json=spec)
            assert r.status_code == 201, r.text
            cid = r.json()["id"]
            wait_state(c, cid, "running", timeout=60)
            time.sleep(1.0)  # both units are running on the workers
            t0 = time.monotonic()
            assert c.post(f"/campaigns/{cid}/cancel").status_code == 202
            camp = wait_state(c, cid, ("cancelled", "succeeded"), timeout=60)
            seconds = time.monotonic() - t0
            assert camp["state"] == "cancelled"
            assert seconds < timeout + 3, f"the cancel took {seconds:.1f} s with a {timeout} s timeout"
            evs = events(c, cid)
            assert [e["data"]["state"] for e in evs if e["type"] == "state"] == ["running", "cancelling", "cancelled"]
            assert not [e for e in evs if e["type"] == "unit"], "a unit finished before the cancel: too fast a spec"
            store = c.get(f"/campaigns/{cid}/atlas").json()["path"]
            time.sleep(4)  # the abandoned tasks run on in the workers; the lock is gone, so they must not commit
            assert committed_units(spec, store) == set()
            assert camp["progress"]["units_done"] == 0
    finally:
        svc.stop()
