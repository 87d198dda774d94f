"""h and -h computed once (:func:`sweep.plan.with_mirrors`), end to end: the atlas of a grid holding both signs
of h, computed by half as many tasks, equals every unit computed as itself (``reference_atlas``: in this
process, no dask, no store), bit for bit; resuming after a unit of a pair was lost copies it from its committed
mirror, and after both were lost computes them as one task again; an atlas extended to the other sign of h
copies every new unit. On a LocalCluster with worker processes (the CLI runner's driver) and on the service's
asynchronous driver (its ``unit`` events: one per unit, the mirrors named as such).
"""

from __future__ import annotations

import asyncio

import numpy as np
import pytest

from sweep import store as st_store
from sweep.plan import DONE, make_plan
from sweep.runner import make_local_cluster, run_campaign
from sweep.spec import parse_spec
from tests.conftest import assert_atlas_equal, reference_atlas, spec_dict

pytestmark = [pytest.mark.cluster, pytest.mark.filterwarnings("ignore:Port .* is already in use:UserWarning")]


def _spec(path) -> dict:
    """8 units (2 branches x h = -0.05, 0.05 x 2 c1 blocks), 4 of them mirrors; the tridiagonal spectrum with an
    audit and the default verdict (its larger lattices), so that every kind of atlas variable is in play."""
    spec = spec_dict(path, omega={"start": -0.1, "stop": 0.6, "num": 10}, c1=[0.3, 0.5, 0.7], h=[-0.05, 0.05],
                     gamma=[0.04])
    spec["solver"].update(spectrum="tridiagonal", audit_fraction=0.3)
    return spec


@pytest.fixture(scope="module")
def client():
    from distributed import Client

    with make_local_cluster(2, dashboard_address=None) as cluster, Client(cluster) as c:
        yield c


def test_a_grid_with_both_signs_of_h_computes_each_pair_once_and_the_same_atlas(tmp_path, client):
    store = tmp_path / "atlas.zarr"
    spec = _spec(store)
    plan = make_plan(parse_spec(spec))
    said: list[str] = []
    result = run_campaign(spec, client=client, progress=False, say=said.append)
    assert (result.units_computed, result.units_mirrored, result.units_failed) == (8, 4, 0), said
    assert result.points_computed == plan.n_points
    computed = [r for r in result.units if r.mirror_of is None]
    mirrored = [r for r in result.units if r.mirror_of is not None]
    assert len(computed) == 4 and all(r.unit.h == 0.05 and r.compute_seconds > 0 for r in computed)
    assert all(r.unit.h == -0.05 and r.compute_seconds == 0 for r in mirrored)
    assert sorted(r.mirror_of for r in mirrored) == sorted(plan.mirror(r.unit).name for r in mirrored)
    assert any("8 to compute (4 of them at -h" in line for line in said), said
    assert any(line.startswith("done: 8 units computed (4 as mirrors at -h), 0 failed") for line in said), said
    reference = reference_atlas(spec)  # every unit computed as itself
    assert (reference["status"] == 1).sum() > 30 and np.isfinite(reference["spectrum_audit"]).any()
    ds = st_store.open_dataset(store)
    assert_atlas_equal(ds, reference)
    assert st_store.verify(plan, store) == []

    # a unit at -h lost alone (a run killed between its two commits), and a unit at +h lost alone: each is
    # copied from its committed mirror (no compute), and the atlas is the same
    pair = [u for u in plan.units() if u.h == 0.05]
    st_store.uncommit(store, plan.mirror(pair[0]))
    st_store.uncommit(store, pair[1])
    said.clear()
    again = run_campaign(spec, client=client, progress=False, say=said.append)
    assert (again.units_computed, again.units_mirrored) == (2, 2), said
    assert sorted(r.unit.name for r in again.units) == sorted([plan.mirror(pair[0]).name, pair[1].name])
    assert all(r.compute_seconds == 0 and r.mirror_of == plan.mirror(r.unit).name for r in again.units)
    assert any("2 copied from their committed mirror" in line for line in said), said
    assert any(line.startswith("done: 2 units computed (2 as mirrors of a unit at the other sign of h)")
               for line in said), said
    assert_atlas_equal(st_store.open_dataset(store), reference)
    # both of a pair lost: one task again
    st_store.uncommit(store, pair[2])
    st_store.uncommit(store, plan.mirror(pair[2]))
    third = run_campaign(spec, client=client, progress=False, say=said.append)
    assert (third.units_computed, third.units_mirrored) == (2, 1)
    assert_atlas_equal(st_store.open_dataset(store), reference)


@pytest.mark.parametrize("signs", [(0.05, -0.05), (-0.05, 0.05)], ids=["to -h", "to +h"])
def test_an_atlas_extended_to_the_other_sign_of_h_copies_every_new_unit(tmp_path, client, signs):
    from sweep import extend

    have, add = signs
    store = tmp_path / "atlas.zarr"
    spec = _spec(store)
    spec["grid"]["h"] = [have]
    first = run_campaign(spec, client=client, progress=False, say=None)
    assert (first.units_computed, first.units_mirrored) == (4, 0)
    grown = extend.check_extension(store, add={"h": [add]})
    said: list[str] = []
    result = run_campaign(grown, client=client, progress=False, say=said.append, extend=True)
    plan = make_plan(grown)
    assert (result.units_computed, result.units_mirrored, result.units_failed) == (4, 4, 0), said
    assert all(r.unit.h == add and r.compute_seconds == 0 and r.mirror_of == plan.mirror(r.unit).name
               for r in result.units)
    assert any("4 to compute (4 copied from their committed mirror" in line for line in said), said
    assert_atlas_equal(st_store.open_dataset(store), reference_atlas(grown.to_json_dict()))  # bit for bit
    assert st_store.verify(plan, store) == []


def test_the_service_driver_sends_one_event_per_unit_the_mirrors_named(tmp_path):
    from distributed import Client, LocalCluster

    from sweep.service.engine import drive

    path = tmp_path / "atlas.zarr"
    spec = parse_spec(_spec(path))
    plan = make_plan(spec)

    async def body():
        seen = []
        async with LocalCluster(n_workers=1, threads_per_worker=2, processes=False, asynchronous=True,
                                dashboard_address=None) as cluster, Client(cluster, asynchronous=True) as c:
            outcome = await drive(spec, path, c, stop=asyncio.Event(), abort=asyncio.Event(), cancel_timeout=60,
                                  on_unit=lambda res, counts: seen.append((res.unit.name, res.mirror_of,
                                                                           counts["units_done"], res.points)))
        return outcome, seen

    outcome, seen = asyncio.run(body())
    assert outcome.kind == "complete" and outcome.units_computed == plan.n_units == len(seen)
    assert sorted(name for name, *_ in seen) == sorted(u.name for u in plan.units())
    assert [done for _, _, done, _ in seen] == list(range(1, plan.n_units + 1))
    assert sum(points for *_, points in seen) == plan.n_points
    by_name = {u.name: u for u in plan.units()}
    mirrors = [(name, of) for name, of, *_ in seen if of is not None]
    assert len(mirrors) == 4 and all(by_name[name].h == -0.05 and plan.mirror(by_name[name]).name == of
                                     for name, of in mirrors)
    assert np.all(st_store.scan(plan, path).states == DONE)
    assert_atlas_equal(st_store.open_dataset(path), reference_atlas(_spec(path)))
