"""Growing an atlas with a unit committed as failed: the failed unit is data, kept (moved to its new chunk key) and
not computed again, and the grown atlas equals, value for value, the grown grid computed from scratch.

The failure is deterministic (a worker plugin makes ``compute_unit`` raise for branch 1 at the c1 block that
starts at 0.45, at every gamma), so from scratch the same units fail the same way. A real LocalCluster (2
processes) computes; the stores are real zarr stores on disk.
"""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from sweep import extend
from sweep import store as st_store
from sweep.plan import DONE, make_plan
from sweep.plan import FAILED as UNIT_FAILED
from sweep.runner import BLAS_ENV, run_campaign
from tests.extend_support import assert_same_atlas, base_spec, grown_dict
from tests.test_campaign_failures import _saboteur
from workers import status as st

pytestmark = [pytest.mark.cluster]

FAILING_C1 = 0.45  # the base grid's blocks are [0.15, 0.3 | 0.45, 0.6 | 0.75]: the middle unit fails


def _states(path) -> np.ndarray:
    return st_store.scan(make_plan(st_store.read_spec(path)), path).states


def test_a_failed_unit_is_kept_on_extension_and_the_atlas_equals_scratch(tmp_path):
    from distributed import Client, LocalCluster

    base, scratch = tmp_path / "base.zarr", tmp_path / "scratch.zarr"
    add = {"gamma": [0.02]}  # prepended: every old unit, the failed one too, moves to a new chunk key
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0",
                      env=dict(BLAS_ENV)) as cluster, Client(cluster) as client:
        client.register_plugin(_saboteur(raise_c1=FAILING_C1, kill_c1=-1.0))
        made = run_campaign(base_spec(base), client=client, progress=False, say=None)
        assert (made.units_computed, made.units_failed) == (2, 1)
        assert _states(base).tolist() == [[[[DONE, UNIT_FAILED, DONE]]]]
        grown_path = tmp_path / "grown.zarr"
        shutil.copytree(base, grown_path)
        messages: list[str] = []
        grown = run_campaign(extend.check_extension(grown_path, add=add), client=client, progress=False,
                             say=messages.append, extend=True)
        run_campaign(grown_dict(scratch, add), client=client, progress=False, say=None)

    # only the new panel's 3 units ran (its unit at c1 = 0.45 fails, as from scratch); the old failed unit was
    # moved as it is, counted as committed, and not computed again
    assert (grown.units_already_done, grown.units_computed, grown.units_failed) == (3, 2, 1)
    entry = json.loads(st_store.read_attrs(grown_path)[extend.EXTENSIONS_ATTR])[-1]
    assert (entry["units_kept"], entry["units_moved"], entry["units_to_compute"]) == (0, 3, 3)
    assert any("1 failed (retry with --retry-failed)" in m for m in messages), messages
    assert_same_atlas(grown_path, scratch)
    states = _states(grown_path)
    assert states.tolist() == [[[[DONE, UNIT_FAILED, DONE]], [[DONE, UNIT_FAILED, DONE]]]]
    ds = st_store.open_dataset(grown_path).load()
    bad = ds.c1.isin([0.45, 0.6]).values
    assert (ds.status.values[..., bad, :] == st.FAILED).all() and (ds.status.values[..., ~bad, :] != st.FAILED).all()


def test_the_layout_keeps_a_whole_failed_unit_and_computes_a_block_made_of_its_parts(tmp_path):
    """Pure layout: a failed unit that is the whole of a grown unit is kept or moved; one cut by an inserted c1
    value (its parts in other blocks) is computed, so that the grown units equal the ones from scratch."""
    from sweep.spec import parse_spec

    old = make_plan(parse_spec(base_spec(tmp_path / "a.zarr")))
    states = np.array([[[[DONE, UNIT_FAILED, DONE]]]], dtype=np.int8)
    appended = make_plan(extend.grown_spec(old.spec, add={"gamma": [0.06]}))
    layout = extend.plan_layout(old, appended, states)
    assert sorted(layout.kept) == [(0, 0, 0, 0), (0, 0, 0, 1), (0, 0, 0, 2)] and layout.computed == 3
    # c1 = 0.5 inserted: blocks [0.15, 0.3 | 0.45, 0.5 | 0.6, 0.75]; 0.45 and 0.6 are parts of the failed unit
    cut = make_plan(extend.grown_spec(old.spec, add={"c1": [0.5]}))
    layout = extend.plan_layout(old, cut, states)
    assert layout.kept == [(0, 0, 0, 0)] and layout.copied == [] and layout.computed == 2
    # c1 = 0.1 inserted at the front: every block shifts, and each holds a new value or a part of the failed unit
    front = make_plan(extend.grown_spec(old.spec, add={"c1": [0.1, 0.9]}))
    layout = extend.plan_layout(old, front, states)  # [0.1, 0.15 | 0.3, 0.45 | 0.6, 0.75 | 0.9]: new or failed parts
    assert layout.kept == [] and layout.copied == [] and layout.computed == 4
