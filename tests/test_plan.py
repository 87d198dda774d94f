"""The plan: units tile the grid exactly, line up with the zarr chunks, and pending units follow the status."""

from __future__ import annotations

import copy

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as hs

from sweep.plan import DONE, FAILED, PENDING, make_plan, pending_units, unit_states, with_mirrors
from sweep.spec import parse_spec
from tests.conftest import SMALL_SPEC
from workers import status as st


def _plan(n_c1=5, per_unit=2, n_omega=8, branch="both", h=(0.05,), gamma=(0.04,), method="phase-locked"):
    d = copy.deepcopy(SMALL_SPEC)
    d["solver"]["method"] = method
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


def test_a_unit_at_minus_h_is_committed_by_the_task_of_its_mirror_at_plus_h():
    """With both signs of an h on the grid, each pair of units (same branch, gamma, c1 block) is one task, at
    h > 0, carrying the unit at -h; an h without its -h, h = 0, a pair with one unit committed, and the general
    path are units of their own. Every pending unit is committed by exactly one task."""
    plan = _plan(h=(-0.07, -0.05, 0.0, 0.05, 0.1))  # one pair (+-0.05); -0.07, 0 and 0.1 alone
    for u in plan.units():
        m = plan.mirror(u)
        if abs(u.h) == 0.05:
            assert (m.h, m.branch, m.gamma, m.c1_start, m.c1_stop) == (-u.h, u.branch, u.gamma, u.c1_start, u.c1_stop)
            assert plan.mirror(m) == u
        else:
            assert m is None, u
    states = np.full(plan.unit_shape, PENDING, dtype=np.int8)
    tasks = with_mirrors(plan, pending_units(plan, states))
    covered = [t.name for t in tasks] + [m.name for t in tasks for m in t.mirrors]
    assert sorted(covered) == sorted(u.name for u in plan.units())  # each unit once
    assert len(tasks) == plan.n_units * 4 // 5  # the 6 units at h = -0.05 ride along
    assert [t.h for t in tasks if t.mirrors] == [0.05] * 6 and all(m.h == -0.05 for t in tasks for m in t.mirrors)
    assert [t.name for t in tasks] == sorted((t.name for t in tasks), key=lambda n: tuple(map(int, n.split("-"))))
    keys = {plan.key(t) for t in tasks}
    assert len(keys) == len(tasks) and not keys & {plan.key(u) for u in plan.units() if abs(u.h) == 0.05}
    # one unit of a pair committed (or left pending alone by a run killed between the two commits): the other
    # is computed as itself
    rep = next(t for t in tasks if t.mirrors)
    states[rep.index] = DONE  # the unit at +h is done, its mirror is not
    other = next(t for t in tasks if t.mirrors and t.index != rep.index)
    states[other.mirrors[0].index] = FAILED  # the unit at -h is failed: its partner alone, unless retried
    alone = with_mirrors(plan, pending_units(plan, states))
    assert rep.mirrors[0].index in [t.index for t in alone] and rep.index not in [t.index for t in alone]
    assert next(t for t in alone if t.index == rep.mirrors[0].index).mirrors == ()
    assert next(t for t in alone if t.index == other.index).mirrors == ()
    retried = with_mirrors(plan, pending_units(plan, states, retry_failed=True))
    assert next(t for t in retried if t.index == other.index).mirrors == other.mirrors
    # with the unit states: a unit whose mirror is committed copies it; one whose mirror failed is computed
    known = with_mirrors(plan, pending_units(plan, states), states)
    copy = next(t for t in known if t.index == rep.mirrors[0].index)
    assert copy.copy_of == rep and copy.mirrors == () and copy.commits == 1
    assert next(t for t in known if t.index == other.index).copy_of is None
    assert sum(t.copy_of is not None for t in known) == 1
    assert plan.key(copy) != plan.key(plan.unit(copy.index))  # a copy task is not the unit's compute task
    assert [t.name for t in known] == [t.name for t in alone]
    # the general path: no mirrors (its iterates at -h are its own)
    general = _plan(h=(-0.05, 0.05), method="general")
    assert all(general.mirror(u) is None for u in general.units())
    assert len(with_mirrors(general, list(general.units()))) == general.n_units
