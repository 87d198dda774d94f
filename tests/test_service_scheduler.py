"""Killing the dask scheduler mid-campaign: the campaign goes back to the queue (never failed), /health says
so, and it finishes once a scheduler is back, with the same atlas as an uninterrupted run.

"Mid-campaign" is made certain by a :class:`tests.unit_gate.UnitGate` in the external workers: three units are
let through one at a time and the scheduler is killed while the fourth is held in its worker. That the campaign
stays queued while no scheduler is there is checked after the service has failed to reconnect (its /health
reports the connection error), not after a sleep."""

from __future__ import annotations

import numpy as np
import pytest

from sweep.spec import parse_spec, spec_hash
from tests.test_service_restart import gated_spec, let_through
from tests.test_service_support import (
    DaskProcesses,
    Service,
    add_token,
    assert_atlas_equal,
    events,
    reference_atlas,
    wait_for,
    wait_state,
)
from tests.unit_gate import UnitGate
from workers import status as st

pytestmark = [pytest.mark.slow, pytest.mark.cluster]


def test_losing_the_scheduler_requeues_and_finishes_later(tmp_path):
    state = tmp_path / "state"
    token = add_token(state, "alice")
    spec = gated_spec()
    store = state / "atlases" / f"{spec_hash(parse_spec(spec))}.zarr"
    gate = UnitGate(tmp_path / "gate")
    dask = DaskProcesses(tmp_path, env=gate.env())
    svc = Service(state, "--scheduler", dask.address)
    try:
        dask.start()
        svc.start()
        with svc.client(token) as c:
            cid = c.post("/campaigns", json=spec).json()["id"]
            released = let_through(gate, 3)  # and the fourth is held: the campaign cannot finish before the kill
            dask.kill()
            camp = wait_state(c, cid, ("queued", "failed", "succeeded"), timeout=60)
            assert camp["state"] == "queued", camp
            assert camp["progress"]["units_done"] == len(released) == 3
            health = wait_for(lambda: c.get("/health").json(), lambda h: h["status"] == "degraded", 30)
            assert health["scheduler"]["connected"] is False and health["scheduler"]["lost_since"]
            # the loss is reported as "client status ..." or "no heartbeat: ..."; a failed reconnection as the
            # connection's own error: once that is there, the service has tried the dead scheduler again
            health = wait_for(lambda: c.get("/health").json(),
                              lambda h: not (h["scheduler"]["last_error"] or "client status").startswith(
                                  ("client status", "no heartbeat")), 120)
            assert health["scheduler"]["connected"] is False
            assert c.get(f"/campaigns/{cid}").json()["state"] == "queued"  # stays queued, not failed

            gate.release()  # every unit from now on
            dask.start()
            camp = wait_state(c, cid, "succeeded", timeout=180)
            evs = events(c, cid)
            health = c.get("/health").json()
        assert health["status"] == "ok" and health["scheduler"]["reconnects"] >= 2
        states = [e["data"]["state"] for e in evs if e["type"] == "state"]
        assert states == ["running", "queued", "running", "succeeded"]
        lost = next(e for e in evs if e["type"] == "state" and e["data"]["state"] == "queued")
        assert "scheduler" in lost["data"]["reason"]
        # the second run computed exactly the units not committed before the kill (the held fourth among them)
        computed = [e["data"]["unit"] for e in evs if e["type"] == "unit" and e["seq"] > lost["seq"]]
        assert not set(computed) & set(released), "a committed unit was computed again"
        assert len(computed) == len(set(computed)) == camp["progress"]["units_total"] - len(released)
        assert not any(e["data"]["failed"] for e in evs if e["type"] == "unit")
        assert camp["progress"]["units_failed"] == 0
        import xarray as xr

        assert not np.any(xr.open_zarr(store)["status"].values == st.FAILED)
        assert_atlas_equal(store, reference_atlas(spec))
    finally:
        svc.stop()
        dask.stop()
