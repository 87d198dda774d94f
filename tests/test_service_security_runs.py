"""The service's defences that need campaigns to run (issue 13, items 4, 8 and 12), against a real `sweep serve`.

- ``/summary`` is computed once per atlas version however many ask at once, in a process of its own, and
  gives the numbers of ``sweep show --json`` (an independent path: the CLI's row-by-row read-out);
- ``DELETE ?purge_atlas=true`` cannot delete the atlas of a submission of the same spec that comes while
  the deletion runs;
- a second user's identical spec gets a campaign of its own that completes from the one atlas.
"""

from __future__ import annotations

import json
import os
import threading
from pathlib import Path

import pytest

from tests.test_service_security_support import dask_cluster
from tests.test_service_support import (
    Service,
    add_token,
    assert_atlas_equal,
    committed_units,
    events,
    reference_atlas,
    sweep,
    tiny_spec,
    wait_for,
    wait_state,
)

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def svc(tmp_path_factory):
    state = tmp_path_factory.mktemp("runs-state")
    tokens = {u: add_token(state, u) for u in ("alice", "bob")}
    with dask_cluster(tmp_path_factory.mktemp("runs-dask")) as address:
        service = Service(state, "--scheduler", address, "--max-running", "2", "--user-max-running", "1")
        service.tokens = tokens
        try:
            service.start(timeout=300)
            yield service
        finally:
            service.stop()


def test_summary_is_computed_once_per_atlas_version_and_matches_sweep_show(svc):
    spec = tiny_spec(cells=9)
    with svc.client(svc.tokens["alice"]) as c:
        camp = c.post("/campaigns", json=spec).json()
        camp = wait_state(c, camp["id"], "succeeded")
        store = Path(c.get(f"/campaigns/{camp['id']}/atlas").json()["path"])
    results: list = [None] * 6

    def ask(i: int) -> None:
        with svc.client(svc.tokens["alice"], timeout=120) as c:
            results[i] = c.get(f"/campaigns/{camp['id']}/summary")

    threads = [threading.Thread(target=ask, args=(i,)) for i in range(len(results))]
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)
    assert all(r is not None and r.status_code == 200 for r in results), [getattr(r, "text", r) for r in results]
    bodies = [r.json() for r in results]
    assert all(b == bodies[0] for b in bodies)
    show = sweep("show", os.fspath(store), "--json")
    assert show.returncode == 0, show.stderr
    assert bodies[0]["rows"] == json.loads(show.stdout)["rows"]
    assert bodies[0]["tol"] == json.loads(show.stdout)["tol"]
    computed = [line for line in svc.log().splitlines() if f"summary of atlas {store.name[:12]}" in line]
    assert len(computed) == 1, computed  # six callers, one computation
    with svc.client(svc.tokens["alice"]) as c:  # another tolerance is another computation, cached as well
        assert c.get(f"/campaigns/{camp['id']}/summary", params={"tol": 0.5}).status_code == 200
        assert c.get(f"/campaigns/{camp['id']}/summary", params={"tol": 0.5}).status_code == 200
    computed = [line for line in svc.log().splitlines() if f"summary of atlas {store.name[:12]}" in line]
    assert len(computed) == 2, computed


def test_purge_does_not_delete_the_atlas_of_a_new_submission_of_the_spec(svc):
    spec = tiny_spec(cells=10, h=[0.11])
    with svc.client(svc.tokens["alice"]) as a, svc.client(svc.tokens["bob"]) as b:
        first = wait_state(a, a.post("/campaigns", json=spec).json()["id"], "succeeded")
        store = Path(a.get(f"/campaigns/{first['id']}/atlas").json()["path"])
        # many files, so that deleting the atlas takes long enough for a submission to come meanwhile
        junk = store / "junk"
        junk.mkdir()
        for i in range(20_000):
            (junk / f"f{i}").touch()
        done: dict = {}
        deleter = threading.Thread(target=lambda: done.update(r=a.delete(f"/campaigns/{first['id']}",
                                                                          params={"purge_atlas": "true"})))
        deleter.start()
        # the deletion has begun: the atlas is gone from its place or losing files
        wait_for(lambda: not (store / "zarr.json").exists() or not junk.exists()
                 or sum(1 for _ in os.scandir(junk)) < 20_000, lambda gone: gone, 60, interval=0.005)
        second = b.post("/campaigns", json=spec)
        assert second.status_code == 201, second.text
        deleter.join(120)
        assert done["r"].status_code == 204
        camp = wait_state(b, second.json()["id"], "succeeded")
        assert camp["spec_hash"] == first["spec_hash"]
        # the new campaign's atlas is whole, after the deletion finished
        assert committed_units(spec, store) == {u for u in _unit_names(spec)}
        assert_atlas_equal(store, reference_atlas(spec))
        assert not junk.exists()
        leftovers = [p.name for p in store.parent.iterdir() if ".deleted-" in p.name]
        assert leftovers == [], leftovers


def _unit_names(spec: dict) -> set[str]:
    from sweep.plan import make_plan
    from sweep.spec import parse_spec

    plan = make_plan(parse_spec(spec))
    return {u.name for u in plan.units()}


def test_identical_spec_of_another_user_gets_its_own_campaign_and_completes_from_the_atlas(svc):
    spec = tiny_spec(cells=12, h=[0.13], omega={"start": -0.1, "stop": 0.6, "num": 12})
    with svc.client(svc.tokens["alice"]) as a, svc.client(svc.tokens["bob"]) as b:
        first = a.post("/campaigns", json=spec)
        assert first.status_code == 201
        second = b.post("/campaigns", json=spec)
        assert second.status_code == 201, second.text  # not a 409 naming alice's campaign
        assert first.json()["id"] not in second.text
        assert second.json()["id"] != first.json()["id"]
        one = wait_state(a, first.json()["id"], "succeeded")
        two = wait_state(b, second.json()["id"], "succeeded")
        assert one["spec_hash"] == two["spec_hash"]
        n_units = len(_unit_names(spec))
        computed = [e for e in events(a, one["id"]) + events(b, two["id"]) if e["type"] == "unit"]
        assert len(computed) == n_units  # one writer: each unit computed once, by either campaign
        assert two["progress"]["units_done"] == n_units and one["progress"]["units_done"] == n_units
        assert_atlas_equal(b.get(f"/campaigns/{two['id']}/atlas").json()["path"], reference_atlas(spec))
