"""Validation through the service: a real `sweep serve` on 127.0.0.1 computes a campaign, then
``POST /v1/campaigns/{id}/validation`` runs a small stratified sample in the Klein-Gordon chain on the service's
workers. The table (the group in the atlas, and the JSON of ``GET``) equals ``run_validation`` on a copy of the
atlas with the same options; the events carry one ``validation`` event per unit; another user gets 404, bad
options 422, a campaign still computing 409, other options on a validated atlas 409.

Tolerance: the service and the reference run the same numerics on the same inputs, so the figures agree to
1e-12 relative (exactly, in practice); the timings (``compute_seconds``, ``cpu_seconds``) are left out.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
import xarray as xr

from tests.conftest import assert_validation_equal
from tests.test_service_support import Service, add_token, events, tiny_spec, wait_for, wait_state

pytestmark = [pytest.mark.cluster, pytest.mark.slow, pytest.mark.timeout(1800)]  # the chain compiles (numba)

OPTIONS = {"size": 4, "seed": 1, "eps": [0.05], "T": 10.0}  # t = 2T / eps^2 = 8000 per chain: cheap


@pytest.fixture(scope="module")
def svc(tmp_path_factory):
    state = tmp_path_factory.mktemp("service-state")
    service = Service(state, "--workers", "2", "--max-running", "2")
    service.tokens = {u: add_token(state, u) for u in ("alice", "bob")}
    try:
        service.start(timeout=300)  # a loaded machine starts the embedded cluster slowly
        yield service
    finally:
        service.stop()


def test_a_validation_through_the_service_equals_run_validation(svc, tmp_path):
    from sweep.runner import run_validation

    with svc.client(svc.tokens["alice"], timeout=120) as alice, svc.client(svc.tokens["bob"], timeout=120) as bob:
        r = alice.post("/campaigns", json=tiny_spec())
        assert r.status_code == 201, r.text
        cid = r.json()["id"]
        assert wait_state(alice, cid, {"succeeded", "failed"}, timeout=900)["state"] == "succeeded"
        path = Path(alice.get(f"/campaigns/{cid}/atlas").json()["path"])
        copy = tmp_path / "copy.zarr"
        shutil.copytree(path, copy, ignore=shutil.ignore_patterns(".sweep-lock.json"))

        assert bob.post(f"/campaigns/{cid}/validation", json=OPTIONS).status_code == 404
        assert bob.get(f"/campaigns/{cid}/validation").status_code == 404
        for bad, field in (({"eps": [0.05, 0.05]}, "--eps"), ({"eps": [0.9]}, "--eps"), ({"size": 0}, "size"),
                           ({"T": -1}, "T"), ({"colour": 1}, "colour")):
            r = alice.post(f"/campaigns/{cid}/validation", json=dict(OPTIONS, **bad))
            assert r.status_code == 422 and field in r.text, (bad, r.text)
        assert alice.get(f"/campaigns/{cid}/validation").json()["state"] == "none"

        busy = alice.post("/campaigns", json=tiny_spec(cells=11))  # queued or running, not finished
        assert busy.status_code == 201, busy.text
        r = alice.post(f"/campaigns/{busy.json()['id']}/validation", json=OPTIONS)
        assert r.status_code == 409 and r.json()["type"].endswith("/not-finished"), r.text
        assert alice.post(f"/campaigns/{busy.json()['id']}/cancel").status_code == 202  # the workers are ours

        r = alice.post(f"/campaigns/{cid}/validation", json=OPTIONS)
        assert r.status_code == 202, r.text
        assert r.json()["state"] in ("validating", "validated")
        got = wait_for(lambda: alice.get(f"/campaigns/{cid}/validation").json(),
                       lambda s: s["state"] in ("validated", "failed"), timeout=600, interval=0.5)
        assert got["state"] == "validated" and got["run"] == got["units"] == 4 and got["failed"] == 0, got
        unit_events = [e["data"] for e in events(alice, cid) if e["type"] == "validation" and "unit" in e["data"]]
        assert len(unit_events) == 4 and all(e["chain_verdict"] > 0 for e in unit_events), unit_events

        other = alice.post(f"/campaigns/{cid}/validation", json=dict(OPTIONS, seed=2))
        assert other.status_code == 409 and other.json()["type"].endswith("/cannot-validate"), other.text
        assert "--seed" in other.json()["detail"] and str(path) not in other.text  # no server path leaks
        # the campaign succeeded, yet its validation group is rewritten by a validation with other options
        # (--replace): its files are served to be revalidated, never as immutable
        key = next(f["key"] for f in alice.get(f"/campaigns/{cid}/zarr").json()["files"]
                   if f["key"].startswith("validation/"))
        assert "no-cache" in alice.get(f"/campaigns/{cid}/zarr/{key}").headers["cache-control"]

    result = run_validation(copy, **OPTIONS, workers=1, say=None)
    assert result.units_computed == 4
    ref = xr.open_zarr(copy, group="validation").load()
    served = xr.open_zarr(path, group="validation").load()
    assert_validation_equal(served, ref, rtol=1e-12)
    assert served.attrs["options_hash"] == ref.attrs["options_hash"]

    table = got["table"]
    assert table["options_hash"] == ref.attrs["options_hash"] and table["eps"] == [0.05]
    np.testing.assert_array_equal(table["units"]["chain_verdict"], ref["chain_verdict"].values)
    rate = np.array(table["units"]["chain_rate"], dtype=float)
    np.testing.assert_allclose(rate, ref["chain_rate"].values, rtol=1e-12, equal_nan=True)
    np.testing.assert_allclose(table["samples"]["omega"], ref["omega"].values, rtol=1e-12)
    assert sum(row["samples"] for row in table["rows"]) == 4
