"""The Moore-Spence fold solver (``PanelSolver.fold``) on a real fold of G(phi) = K phi + phi^3 - nu phi.

The edge branch has no fold in the physically allowed range (0 < nu <= 0.7, 0.05 <= c1 <= 0.95, 50 cells:
``tests/numbers/fold_scan.py`` shows that the Jacobian's inertia never changes along it, docs/boundaries.md), so
the solver is tested where the model does fold: the 3-site chain (``cells = 2``, paper boundary, couplings c1, c2)
at nu of about 1.59, where a pair of states of the same equation is born (the number of solutions goes from 7 to
11: two folds, mapped into each other by phi -> -phi). The reference is an independent formulation: the last
equation is solved for phi_2 = (nu phi_3 - phi_3^3) / c2, which leaves two equations E(phi_1, phi_3) = 0; the
fold is E = 0 with det dE/d(phi_1, phi_3) = 0, three scalar equations in (phi_1, phi_3, nu) (or c1), solved by
``scipy.optimize.fsolve``: no extended system, no null vector.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
from scipy.optimize import fsolve

from workers.boundaries import CLASS_STABLE, FLAGS, TYPES, Panel, PanelSolver
from workers.lattice import make_lattice

C1, C2 = 0.5, 1.0


@lru_cache
def _roots(nu: float, c1: float = C1, starts: int = 600) -> list[np.ndarray]:
    """The distinct real solutions of the 3-site equation at (nu, c1), from random starts (a fixed seed)."""
    k = make_lattice(2, c1, C2, "paper").k_dense()
    rng = np.random.default_rng(0)
    out: list[np.ndarray] = []
    for _ in range(starts):
        x, _, ier, _ = fsolve(lambda x: k @ x + x**3 - nu * x, rng.normal(size=3) * np.sqrt(abs(nu) + 0.5),
                              fprime=lambda x: k + np.diag(3 * x**2) - nu, full_output=True, xtol=1e-13)
        if ier == 1 and np.max(np.abs(k @ x + x**3 - nu * x)) < 1e-10 and \
                not any(np.max(np.abs(x - y)) < 1e-6 for y in out):
            out.append(x)
    return out


def _reduced(u, *, nu=None, c1=None):
    """E_1, E_2 and det dE/d(phi_1, phi_3), with phi_2 eliminated; u = (phi_1, phi_3, the free parameter)."""
    p1, s, free = u
    nu = free if nu is None else nu
    c1 = free if c1 is None else c1
    p2, dp2 = (nu * s - s**3) / C2, (nu - 3 * s * s) / C2
    e1 = c1 * p2 + p1**3 - nu * p1
    e2 = c1 * p1 + C2 * s + p2**3 - nu * p2
    det = (3 * p1 * p1 - nu) * (C2 + (3 * p2 * p2 - nu) * dp2) - c1 * c1 * dp2
    return [e1, e2, det]


def _new_state(nu_below: float, nu_above: float) -> np.ndarray:
    """A state at nu_above whose branch does not reach nu_below (one of the pair born in between)."""
    below, above = _roots(nu_below), _roots(nu_above)
    fresh = [x for x in above if min(np.max(np.abs(x - y)) for y in below) > 0.05]
    assert len(fresh) == 4, len(fresh)  # two pairs (phi and -phi)
    return fresh[0]


def test_the_3_site_chain_folds_near_nu_1p59():
    """A dense scan: 7 solutions below, 11 above (a fold and its mirror image)."""
    assert len(_roots(1.58)) == 7 and len(_roots(1.60)) == 11


def test_moore_spence_fold_in_nu_and_in_c1_against_the_reduced_system():
    x = _new_state(1.58, 1.60)
    panel = Panel(np.array([1.5, 1.7]), np.array([C1]), np.full((1, 2), CLASS_STABLE), 0.0, 0.0, 1, cells=2, c2=C2)
    solver = PanelSolver(panel)  # conservative: nu = omega
    # along nu at fixed c1
    ref = fsolve(lambda u: _reduced(u, c1=C1), [x[0], x[2], 1.595], xtol=1e-14)
    assert np.max(np.abs(_reduced(ref, c1=C1))) < 1e-12 and 1.58 < ref[2] < 1.60
    pt = solver.fold((1.58, C1), (1.61, C1), (1.60, C1, x), FLAGS["grid_edge"])
    assert pt is not None and pt.type == TYPES["fold"]
    assert abs(pt.omega - ref[2]) < 1e-9 and pt.c1 == C1, (pt.omega, ref[2])
    np.testing.assert_allclose([pt.phi[0], pt.phi[2]], ref[:2], atol=1e-7)
    assert pt.residual < 1e-10
    # J is singular there (the smallest |eigenvalue| of the symmetric Jacobian), and not 1e-3 away
    jac = make_lattice(2, C1, C2).k_dense() + np.diag(3 * pt.phi**2 - pt.nu)
    assert np.min(np.abs(np.linalg.eigvalsh(jac))) < 1e-8
    # along c1 at fixed nu = 1.6: the same fold curve crossed the other way
    ref_c = fsolve(lambda u: _reduced(u, nu=1.6), [x[0], x[2], C1], xtol=1e-14)
    assert 0.45 < ref_c[2] < 0.6
    pt_c = solver.fold((1.6, 0.45), (1.6, 0.6), (1.60, C1, x), FLAGS["grid_edge"])
    assert pt_c is not None and abs(pt_c.c1 - ref_c[2]) < 1e-9 and abs(pt_c.omega - 1.6) < 1e-12, (pt_c.c1, ref_c)


def test_no_fold_is_reported_off_the_fold():
    """A segment that the fold curve does not cross gives no point (the Newton's t leaves the segment)."""
    x = _new_state(1.58, 1.60)
    panel = Panel(np.array([1.5, 1.7]), np.array([C1]), np.full((1, 2), CLASS_STABLE), 0.0, 0.0, 1, cells=2, c2=C2)
    assert PanelSolver(panel).fold((1.60, C1), (1.62, C1), (1.60, C1, x), FLAGS["grid_edge"]) is None
