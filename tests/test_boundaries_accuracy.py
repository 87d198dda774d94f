"""A traced crossing against an independent bisection of max Re lambda(omega) at fixed c1, to 1e-8 in omega.

The reference: the state by Newton from the atlas's own continuation state at the bracket's lower end, the
spectrum by the general path (the dense 2M x 2M linearization L = S J_F of the rotated complex state,
eq:linear_stability_problem, not the reduced sigma formula the tracer uses), the root by plain bisection.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from workers import closed_forms as cf
from workers import status as st
from workers.boundaries import CLASS_NONE, CLASS_STABLE, CLASS_UNSTABLE, FLAGS, KINDS, TYPES, Panel, trace_panel
from workers.lattice import make_lattice, phase_locked_jacobian_banded, phase_locked_residual
from workers.newton import banded_solver, newton
from workers.stability import general_spectrum
from workers.states import solve_line

UNSTABLE_TOL = 1e-8


def _classes(omega, c1s, h, gamma, branch, cells):
    out = np.full((len(c1s), len(omega)), CLASS_NONE)
    for i, c1 in enumerate(c1s):
        a = solve_line(omega, c1, h, gamma, branch, cells=cells).arrays
        ok = a["status"] == st.OK
        out[i, ok] = np.where(a["max_re_lambda"][ok] > UNSTABLE_TOL, CLASS_UNSTABLE, CLASS_STABLE)
    return out


def _bisect_reference(lo: float, hi: float, c1: float, h: float, gamma: float, branch: int, cells: int) -> float:
    """Bisection of [max Re lambda(omega) > tol] on [lo, hi] at fixed c1, general-path spectra."""
    state = solve_line([lo], c1, h, gamma, branch, cells=cells, keep_states=True).states[0]
    z = cf.zeta(h, gamma, branch) if not (h == 0 and gamma == 0) else 1.0
    phi0 = np.real(state.psi / z)
    lat = make_lattice(cells, c1)
    chi = cf.chi(h, gamma)

    def unstable(omega: float) -> bool:
        nu = omega - branch * chi
        r = newton(lambda x: phase_locked_residual(x, lat, nu), lambda x: phase_locked_jacobian_banded(x, lat, nu),
                   banded_solver(1, 1), phi0, tol=1e-12, max_iter=40)
        assert r.converged
        psi = z * r.x
        x = np.ravel(np.column_stack([psi.real, psi.imag]))
        lam = general_spectrum(x, lat, omega, gamma, h, with_mode=False).leading
        return lam.real > (UNSTABLE_TOL if gamma == 0 else 0.0)

    u_lo = unstable(lo)
    assert u_lo != unstable(hi)
    while hi - lo > 1e-11:
        mid = 0.5 * (lo + hi)
        if unstable(mid) == u_lo:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def _row_crossings(result, c1):
    return [p for c in result.curves if c.kind == KINDS["stability"] for p in c.points
            if p.flag == FLAGS["grid_edge"] and p.c1 == c1]


@pytest.mark.slow
def test_driven_s_minus_1_against_bisection():
    """s = -1, (Gamma, h) = (0.04, 0.05), 50 cells: c1 = 0.6 loses stability at omega = 0.33941 (oscillatory)."""
    omega = np.round(np.arange(0.30, 0.401, 0.02), 12)
    c1s = [0.55, 0.6, 0.62]
    g, h, b, cells = 0.04, 0.05, -1, 50
    panel = Panel(omega, np.array(c1s), _classes(omega, c1s, h, g, b, cells), h, g, b, cells=cells)
    result = trace_panel(panel, existence=False, refine=0)
    for c1 in c1s:
        pts = _row_crossings(result, c1)
        assert len(pts) == 1, (c1, pts)
        p = pts[0]
        j = int(np.searchsorted(omega, p.omega))
        ref = _bisect_reference(omega[j - 1], omega[j], c1, h, g, b, cells)
        assert abs(p.omega - ref) < 1e-8, (c1, p.omega, ref)
        assert p.type == TYPES["oscillatory"] and p.imag > 1.0
    at_06 = _row_crossings(result, 0.6)[0]
    np.testing.assert_allclose(at_06.omega, 0.339413, atol=5e-7)  # PHYSICS.md section 5 (N = 50)
    # the number docs/figures.md quotes
    text = (Path(__file__).resolve().parents[1] / "docs" / "figures.md").read_text()
    quoted = re.search(r"loses stability at ω = (0\.\d+)", text)
    assert quoted is not None and abs(float(quoted.group(1)) - at_06.omega) < 10 ** -(len(quoted.group(1)) - 2)


@pytest.mark.slow
def test_conservative_branch_plus_1_against_bisection():
    """The conservative lattice (s = +1, Gamma = h = 0): a bracketing bisection (Re lambda ~ sqrt past a Krein
    collision), against the general-path bisection."""
    omega = np.round(np.arange(0.30, 0.501, 0.025), 12)
    c1s = [0.38, 0.4]
    g, h, b, cells = 0.0, 0.0, 1, 25
    panel = Panel(omega, np.array(c1s), _classes(omega, c1s, h, g, b, cells), h, g, b, cells=cells)
    result = trace_panel(panel, existence=False, refine=0)
    checked = 0
    for c1 in c1s:
        for p in _row_crossings(result, c1):
            j = int(np.searchsorted(omega, p.omega))
            ref = _bisect_reference(omega[j - 1], omega[j], c1, h, g, b, cells)
            assert abs(p.omega - ref) < 1e-8, (c1, p.omega, ref)
            checked += 1
    assert checked >= 1
