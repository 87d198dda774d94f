"""The verdict against lattice-size scans computed here, and the finite-size table of PHYSICS.md section 5.

Every scan below is an independent computation: ``solve_point`` (what ``sweep point --cells N`` runs) on each
lattice, one state at a time, against the verdict of ``workers.unit.compute_unit`` (the atlas path, which
recomputes only the unstable points, a line at a time, and stops when the rates settle them).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from workers import status as st
from workers import verdict as vd
from workers.states import solve_point
from workers.unit import compute_unit


def rate(omega, c1, h, gamma, branch, cells, method="phase-locked"):
    s = solve_point(omega, c1, h, gamma, branch, cells=cells, method=method, with_mode=False)
    assert s.status == st.OK, (omega, c1, h, gamma, branch, cells, s.message)
    return s.spectrum.leading.real


def verdict_of(omega, c1, h, gamma, branch, cells=50, **kw):
    out = compute_unit([omega], [c1], h, gamma, branch, cells=cells, **kw)
    return int(out["verdict"][0, 0]), float(out["max_re_lambda_large"][0, 0]), int(out["cells_large"][0, 0])


# ----------------------------------------------------------------- the criterion on closed-form sequences
@pytest.mark.parametrize("n0", [20, 50])
def test_classify_closed_form_sequences(n0):
    cells = [n0, 2 * n0, 4 * n0]
    tol = vd.STABILITY_TOL
    # a finite-size rate ~ 1/N halves per doubling; one ~ 1/N^2 quarters; a converging one approaches r_inf
    assert vd.classify([1e-3 * 50 / n for n in cells], cells, tol) == vd.FINITE_SIZE
    assert vd.classify([1e-3 * (50 / n) ** 2 for n in cells], cells, tol) == vd.FINITE_SIZE
    assert vd.classify([0.02 + 1e-3 * 50 / n for n in cells], cells, tol) == vd.UNSTABLE  # ratio 0.98 per doubling
    assert vd.classify([0.02 * (1 + 1e-4 * k) for k in range(3)], cells, tol) == vd.UNSTABLE
    # ~ N^-0.3: 0.81 per doubling, neither halving nor converging: the lattices do not settle it
    assert vd.classify([1e-3 * (50 / n) ** 0.3 for n in cells], cells, tol) == vd.UNRESOLVED
    assert vd.classify([1e-3, 1.5e-3, 2.25e-3], cells, tol) == vd.UNRESOLVED  # growing with N
    # fell five-fold, then stalled: not settled; grew (the reference lattice underestimated it), then converged: real
    assert vd.classify([1e-4, 2e-5, 2.1e-5], cells, tol) == vd.UNRESOLVED
    assert vd.classify([5e-3, 1e-2, 1.02e-2], cells, tol) == vd.UNSTABLE
    assert vd.classify([1e-3, 4e-4, 0.0], cells, tol) == vd.FINITE_SIZE  # gone on the largest lattice
    assert vd.classify([1e-3, float("nan")], cells, tol) == vd.UNRESOLVED  # no state on the larger lattice
    assert vd.classify([1e-3], cells, tol) == vd.UNRESOLVED  # no larger lattice tried
    assert vd.classify([0.5 * tol], cells, tol) == vd.STABLE
    assert vd.classify([float("nan")], cells, tol) == vd.NO_STATE
    # the ratio is per doubling: 1/N over a factor 4 is 0.5 per doubling
    assert vd.per_doubling_ratio(1.0, 0.25, 50, 200) == pytest.approx(0.5)


def test_codes_are_the_pinned_flags():
    assert vd.FLAGS == {"not_computed": 0, "stable": 1, "unstable": 2, "finite_size": 3, "unresolved": 4,
                        "no_state": 5}
    assert vd.stability_tolerance(0.04) == vd.stability_tolerance(0.0) == vd.STABILITY_TOL
    assert np.all(vd.stability_tolerance(np.array([0.0, 1e-3, 0.1])) == vd.STABILITY_TOL)


# ----------------------------------------------------------------- PHYSICS.md section 5, reproduced
TABLE = [  # (omega, c1, Gamma, h, branch), max Re lambda at N = 25, 50, 100, 200, what it is
    ((0.1, 0.45, 0.0, 0.0, 1), (1.11e-3, 6.52e-4, 3.55e-4, 1.98e-4), vd.FINITE_SIZE),
    ((0.13, 0.6, 0.0, 0.0, 1), (1.50e-3, 2.01e-3, 1.31e-3, 6.76e-4), vd.FINITE_SIZE),
    ((0.37, 0.6, 0.0, 0.0, 1), (3.96e-2, 3.753e-2, 3.749e-2, 3.749e-2), vd.UNSTABLE),
    ((0.6, 0.85, 0.04, 0.05, -1), (0.2263, 0.2255, 0.2251, 0.2250), vd.UNSTABLE),
    ((0.37, 0.6, 0.04, 0.05, -1), (8.30e-3, 8.42e-3, 8.43e-3, 8.43e-3), vd.UNSTABLE),
]


@pytest.mark.parametrize("point,rates,what", TABLE, ids=[str(t[0]) for t in TABLE])
def test_the_finite_size_table_of_physics_md(point, rates, what):
    """The rates at N = 25..200 to the digits the table quotes (half a unit of its last digit, relative 5e-3
    for the 3-digit entries), and the verdict on the default 50-cell reference lattice is the table's."""
    omega, c1, gamma, h, branch = point
    got = [rate(omega, c1, h, gamma, branch, n) for n in (25, 50, 100, 200)]
    for g, r in zip(got, rates):
        digits = len(f"{r:.4e}".split("e")[0].rstrip("0").replace(".", "").lstrip("0"))
        exponent = math.floor(math.log10(abs(r)))
        assert abs(g - r) <= 0.5 * 10.0 ** (exponent - digits + 1) * 1.0001, (got, rates)
    v, large, cells_large = verdict_of(omega, c1, h, gamma, branch, cells=50)
    assert v == what
    assert cells_large == 200  # none of them settles at the first doubling to 1e-3
    assert large == pytest.approx(got[3], rel=1e-9, abs=1e-12)


# ----------------------------------------------------------------- scans: finite size, on both kinds of lattice
FINITE = [  # points found unstable on 50 cells whose rate falls with N: conservative, and driven branch s = -1
    (0.1, 0.45, 0.0, 0.0, 1),
    (0.05, 0.45, 0.001, 0.0, -1),  # Gamma = 0, h = 0.001: chi = 0.001
]


@pytest.mark.parametrize("point", FINITE, ids=[str(p) for p in FINITE])
def test_finite_size_rates_fall_per_doubling_and_are_called_finite_size(point):
    omega, c1, h, gamma, branch = point
    scan = [rate(omega, c1, h, gamma, branch, n) for n in (50, 100, 200, 400)]
    per = [scan[k + 1] / scan[k] for k in range(3)]
    assert scan[0] > 10 * vd.STABILITY_TOL
    # the scan itself: the rate falls with every doubling, by at least a quarter (about halving at large N)
    assert all(q < 0.75 for q in per[1:]), scan
    assert scan[3] < 0.5 * scan[0]
    v, large, cells_large = verdict_of(omega, c1, h, gamma, branch)
    assert v == vd.FINITE_SIZE
    assert cells_large == 200 and large == pytest.approx(scan[2], rel=1e-9, abs=1e-12)


REAL = [  # a real instability on each kind of lattice: conservative, s = +1 (real lambda), s = -1 (oscillatory)
    (0.37, 0.6, 0.0, 0.0, 1),
    (0.37, 0.6, 0.05, 0.04, 1),
    (0.2, 0.3, 0.05, 0.04, 1),
    (0.37, 0.6, 0.05, 0.04, -1),
]


@pytest.mark.parametrize("point", REAL, ids=[str(p) for p in REAL])
def test_real_instabilities_converge_and_are_called_unstable(point):
    omega, c1, h, gamma, branch = point
    scan = [rate(omega, c1, h, gamma, branch, n) for n in (50, 100, 200)]
    assert scan[0] > 1e-3
    assert abs(scan[2] / scan[1] - 1) < 2e-3, scan  # converged (the finite-size ones change by ~50 %)
    v, large, cells_large = verdict_of(omega, c1, h, gamma, branch)
    assert v == vd.UNSTABLE
    assert large == pytest.approx(scan[[50, 100, 200].index(cells_large)], rel=1e-9)


def test_no_larger_lattice_leaves_instabilities_unresolved_and_stable_points_untouched():
    omega = np.linspace(-0.1, 0.5, 13)
    out = compute_unit(omega, [0.45], 0.05, 0.04, -1, cells=20, verdict={"factors": ()})
    status, v, m = out["status"][0], out["verdict"][0], out["max_re_lambda"][0]
    ok = status == st.OK
    assert (v[~ok] == vd.NO_STATE).all()
    assert (v[ok & (m <= vd.STABILITY_TOL)] == vd.STABLE).all()
    assert (v[ok & (m > vd.STABILITY_TOL)] == vd.UNRESOLVED).all()
    assert np.isnan(out["max_re_lambda_large"]).all() and (out["cells_large"] == 0).all()
    assert (v == vd.STABLE).any() and (v == vd.UNRESOLVED).any()


# ----------------------------------------------------------------- the tolerance against the round-off it must cover
@pytest.mark.parametrize("method", ["phase-locked", "general"])
@pytest.mark.parametrize("h,gamma", [(0.0, 0.0), (0.04, 0.04), (0.05, 0.04), (0.05, 1e-6)])
def test_round_off_of_stable_states_is_far_below_the_tolerance(method, h, gamma):
    """Stable states whose exact max Re lambda is 0 (conservative: the gauge mode; h = Gamma: a neutral mode)
    or -Gamma + O(Gamma) < 0: the computed value never exceeds a tenth of the tolerance."""
    s = solve_point(0.1, 0.3, h, gamma, -1 if h else 1, cells=20, method=method)
    assert s.status == st.OK
    assert s.spectrum.leading.real <= 0.1 * vd.stability_tolerance(gamma), s.spectrum.leading
    if gamma == 0.0 or h == gamma:
        assert abs(s.spectrum.leading.real) <= 0.1 * vd.STABILITY_TOL  # marginal: zero to round-off
