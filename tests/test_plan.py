"""The plan: units tile the grid exactly, line up with the zarr chunks, and pending units follow the status."""

from __future__ import annotations

import copy

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as hs

from sweep.plan import DONE, FAILED, PENDING, make_plan, pending_units, unit_states
from sweep.spec import parse_spec
from tests.conftest import SMALL_SPEC
from workers import status as st


def _plan(n_c1=5, per_unit=2, n_omega=8, branch="both", h=(0.05,), gamma=(0.04,)):
    d = copy.deepcopy(SMALL_SPEC)
    d["grid"]["c1"] = [float(x) for x in np.linspace(0.1, 0.9, n_c1)] if n_c1 > 1 else [0.5]
    d["grid"]["omega"] = {"start": -0.1, "stop": 0.6, "num": n_omega}
    d["grid"]["branch"] = branch
    d["grid"]["h"], d["grid"]["gamma"] = [float(x) for x in h], [float(x) for x in gamma]
    d["run"]["c1_per_unit"] = per_unit
    return make_plan(parse_spec(d))


@settings(max_examples=40, deadline=None)
@given(n_c1=hs.integers(1, 23), per=hs.integers(1, 23), n_h=hs.integers(1, 3), n_g=hs.integers(1, 2))
def test_units_tile_the_grid_once_and_align_with_chunks(n_c1, per, n_h, n_g):
    per = min(per, n_c1)
    plan = _plan(n_c1, per, 4, h=np.linspace(0.05, 0.1, n_h), gamma=np.linspace(0.0, 0.04, n_g))
    cover = np.zeros(plan.shape, dtype=int)
    for unit in plan.units():
        cover[unit.selection] += 1
        assert unit.c1_start % plan.chunks[3] == 0
        assert unit.c1_stop - unit.c1_start == min(per, n_c1 - unit.c1_start)
    assert (cover == 1).all()
    assert plan.n_units == len(list(plan.units()))
    assert plan.chunks == (1, 1, 1, per, 4)


def test_unit_parameters_and_keys_are_deterministic():
    plan = _plan()
    u = plan.unit((1, 0, 0, 2))
    assert (u.branch, u.gamma, u.h, u.c1_start, u.c1_stop) == (-1, 0.04, 0.05, 4, 5)
    assert u.region == {"branch": slice(1, 2), "gamma": slice(0, 1), "h": slice(0, 1), "c1": slice(4, 5)}
    assert plan.key(u) == _plan().key(_plan().unit((1, 0, 0, 2)))
    assert len({plan.key(x) for x in plan.units()}) == plan.n_units
    other = _plan(n_omega=9)
    assert other.key(other.unit((1, 0, 0, 2))) != plan.key(u)


def test_pending_follows_the_status():
    plan = _plan()
    status = np.zeros(plan.shape, dtype=np.int8)
    assert (unit_states(plan, status) == PENDING).all()
    assert len(pending_units(plan, unit_states(plan, status))) == plan.n_units
    status[plan.unit((0, 0, 0, 0)).selection] = st.OK
    status[plan.unit((0, 0, 0, 2)).selection] = st.BELOW_ONSET  # the short last block
    status[plan.unit((1, 0, 0, 1)).selection] = st.FAILED
    torn = plan.unit((1, 0, 0, 0))
    status[torn.selection] = st.OK
    status[(1, 0, 0, 1, 3)] = st.NOT_COMPUTED  # one point of the block still holds the fill value
    states = unit_states(plan, status)
    assert states[0, 0, 0, 0] == DONE and states[0, 0, 0, 2] == DONE
    assert states[1, 0, 0, 1] == FAILED and states[1, 0, 0, 0] == PENDING
    names = [u.name for u in pending_units(plan, states)]
    assert names == ["0-0-0-1", "1-0-0-0", "1-0-0-2"]
    assert [u.name for u in pending_units(plan, states, retry_failed=True)] == ["0-0-0-1", "1-0-0-0", "1-0-0-1",
                                                                                "1-0-0-2"]
