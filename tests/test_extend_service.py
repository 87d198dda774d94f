"""Growing an atlas through the service: a real `sweep serve` on 127.0.0.1 computes a campaign, then a spec that
grows it is submitted with ``?grows=ID``; the grown campaign computes only the new units, its atlas equals the
grown grid computed from scratch, and the first campaign's atlas is left as it was. A spec that changes a value
outside the grid is 422 naming the field; another user's campaign is 404. ``sweep submit --grows ID --h ...``
(the CLI side) grows it the same way; its bad input is one line and exit 2, with nothing submitted.
"""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

from tests.test_service_support import (
    Service,
    add_token,
    assert_atlas_equal,
    events,
    reference_atlas,
    sweep,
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


@pytest.fixture(scope="module")
def parent(svc):
    """alice's finished campaign of the tiny spec: its id and its atlas's path."""
    with svc.client(svc.tokens["alice"], timeout=120) as alice:
        first = alice.post("/campaigns", json=tiny_spec())
        assert first.status_code == 201, first.text
        cid = first.json()["id"]
        assert wait_state(alice, cid, {"succeeded", "failed"}, timeout=900)["state"] == "succeeded"
        return cid, alice.get(f"/campaigns/{cid}/atlas").json()["path"]


def test_a_spec_that_grows_an_atlas_computes_only_the_new_units(svc, parent):
    base = tiny_spec()
    # base c1 is linspace(0.15, 0.75, 4) = [0.15, 0.35, 0.55, 0.75] in blocks [0.15, 0.35 | 0.55, 0.75]
    c1 = np.linspace(0.15, 0.75, 4).tolist()  # the exact floats of the base axis (0.55 is 0.5499999999999999)
    grown = tiny_spec(c1=sorted(c1 + [0.45]), gamma=[0.04, 0.06])
    with svc.client(svc.tokens["alice"], timeout=120) as alice, svc.client(svc.tokens["bob"], timeout=120) as bob:
        cid, parent_path = parent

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


def test_sweep_submit_grows_a_campaign_from_the_command_line(svc, parent, tmp_path):
    cid, parent_path = parent
    tokens = {}
    for user in ("alice", "bob"):
        tokens[user] = tmp_path / f"{user}.token"
        tokens[user].write_text(svc.tokens[user])

    def submit(*args, user="alice"):
        return sweep("submit", *args, "--server", svc.url, "--token-file", os.fspath(tokens[user]))

    with svc.client(svc.tokens["alice"], timeout=120) as alice:
        before = len(alice.get("/campaigns").json()["items"])
        bad_spec = tmp_path / "bad.json"
        bad_spec.write_text(json.dumps(dict(tiny_spec(), lattice=dict(tiny_spec()["lattice"], cells=12))))
        for args, field in ((["--grows", cid, "--h", "0.07,abc"], "--h"),
                            (["--grows", cid, "--branch", "2"], "grid.branch"),
                            (["--grows", cid, os.fspath(bad_spec)], "lattice.cells"),
                            (["--grows", cid], "--grows"),  # nothing to add
                            (["--h", "0.07"], "--grows")):  # values without the campaign they grow
            r = submit(*args)
            assert r.returncode == 2, (args, r.stderr)
            assert len(r.stderr.strip().splitlines()) == 1 and field in r.stderr, (args, r.stderr)
        r = submit("--grows", cid, "--h", "0.07", user="bob")
        assert r.returncode == 1 and "404" in r.stderr, r.stderr
        assert len(alice.get("/campaigns").json()["items"]) == before  # nothing was submitted

        r = submit("--grows", cid, "--h", "0.07")
        assert r.returncode == 0, r.stderr
        cid2 = r.stdout.strip()
        assert wait_state(alice, cid2, {"succeeded", "failed"}, timeout=900)["state"] == "succeeded"
        path = alice.get(f"/campaigns/{cid2}/atlas").json()["path"]
        units = [e for e in events(alice, cid2) if e["type"] == "unit"]
    assert path != parent_path
    assert len(units) == 4, [e["data"] for e in units]  # the new h panel of both branches: 2 blocks each
    grown = tiny_spec(h=[0.05, 0.07])
    assert_atlas_equal(path, reference_atlas(dict(grown, run={"store": "x", "c1_per_unit": 2})))
    assert_atlas_equal(parent_path, reference_atlas(dict(tiny_spec(), run={"store": "x", "c1_per_unit": 2})))
