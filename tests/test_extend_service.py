"""Growing an atlas through the service: a real `sweep serve` on 127.0.0.1 computes a campaign, then a spec that
grows it is submitted with ``?grows=ID``; the grown campaign computes only the new units, its atlas equals the
grown grid computed from scratch, and the first campaign's atlas is left as it was. A spec that changes a value
outside the grid is 422 naming the field; another user's campaign is 404.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from tests.test_service_support import (
    Service,
    add_token,
    assert_atlas_equal,
    events,
    reference_atlas,
    tiny_spec,
    wait_state,
)

pytestmark = [pytest.mark.cluster, pytest.mark.slow]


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


def test_a_spec_that_grows_an_atlas_computes_only_the_new_units(svc):
    base = tiny_spec()
    # base c1 is linspace(0.15, 0.75, 4) = [0.15, 0.35, 0.55, 0.75] in blocks [0.15, 0.35 | 0.55, 0.75]
    c1 = np.linspace(0.15, 0.75, 4).tolist()  # the exact floats of the base axis (0.55 is 0.5499999999999999)
    grown = tiny_spec(c1=sorted(c1 + [0.45]), gamma=[0.04, 0.06])
    with svc.client(svc.tokens["alice"], timeout=120) as alice, svc.client(svc.tokens["bob"], timeout=120) as bob:
        first = alice.post("/campaigns", json=base)
        assert first.status_code == 201, first.text
        cid = first.json()["id"]
        assert wait_state(alice, cid, {"succeeded", "failed"}, timeout=900)["state"] == "succeeded"
        parent_path = alice.get(f"/campaigns/{cid}/atlas").json()["path"]

        bad = dict(grown, lattice=dict(grown["lattice"], cells=12))
        r = alice.post("/campaigns", params={"grows": cid}, json=bad)
        assert r.status_code == 422 and "lattice.cells" in r.json()["detail"], r.text
        assert bob.post("/campaigns", params={"grows": cid}, json=grown).status_code == 404

        r = alice.post("/campaigns", params={"grows": cid}, json=grown)
        assert r.status_code == 201, r.text
        cid2 = r.json()["id"]
        assert wait_state(alice, cid2, {"succeeded", "failed"}, timeout=900)["state"] == "succeeded"
        info = alice.get(f"/campaigns/{cid2}/atlas").json()
        assert info["path"] != parent_path
        units = [e for e in events(alice, cid2) if e["type"] == "unit"]
    # grown: 2 branches x 2 gamma x 3 blocks [0.15, 0.35 | 0.45, 0.55 | 0.75]; in the old panels block 0 is kept,
    # block 1 holds the new 0.45 (computed), block 2 is moved; the new gamma panels are computed
    assert len(units) == 12 - 4, [e["data"] for e in units]
    assert_atlas_equal(info["path"], reference_atlas(dict(grown, run={"store": "x", "c1_per_unit": 2})))
    assert_atlas_equal(parent_path, reference_atlas(dict(base, run={"store": "x", "c1_per_unit": 2})))
    import xarray as xr

    history = json.loads(xr.open_zarr(info["path"]).attrs["sweep_extensions"])
    assert history[-1]["added"] == {"gamma": [0.06], "c1": [0.45]} and history[-1]["units_kept"] == 2
