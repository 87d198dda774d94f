"""h -> -h on the same branch, the spectrum's mirror about Re lambda = -Gamma, residuals at ok points.

On the phase-locked path h enters only through chi = sqrt(h^2 - Gamma^2), so h -> -h holds there by
construction; the symmetry is tested on the general path (complex Newton on the full eq:stationary_system),
against psi -> i psi (PHYSICS.md section 3) and a residual written out here from the equation itself. What the
phase-locked path owes is that construction kept exact, bit for bit, in every atlas variable: a campaign commits
a unit at -h as its mirror at +h on that premise (sweep.plan.Plan.mirror).
"""

import numpy as np
import pytest
from numpy.testing import assert_allclose

from workers import status as st
from workers.states import solve_point
from workers.unit import VARIABLES, compute_unit

OMEGA = np.linspace(-0.1, 0.6, 29)


def stationary_residual(psi, omega, c1, c2, gamma, h):
    """F(psi) of eq:stationary_system on the paper's chain (M = 2N - 1 sites, bonds c1, c2, c1, ...), from scratch."""
    m = psi.size
    kappa = np.where(np.arange(m - 1) % 2 == 0, c1, c2)
    k_psi = np.zeros_like(psi)
    k_psi[:-1] += kappa * psi[1:]
    k_psi[1:] += kappa * psi[:-1]
    return k_psi + np.abs(psi) ** 2 * psi - (omega + 1j * gamma) * psi + h * np.conj(psi)


@pytest.mark.parametrize("branch", [1, -1])
def test_sign_of_h_is_not_physics(branch):
    """The general path's atlas at -h equals the one at +h on the same branch."""
    c1 = [0.3, 0.6]
    a = compute_unit(OMEGA, c1, 0.05, 0.04, branch, cells=12, method="general")
    b = compute_unit(OMEGA, c1, -0.05, 0.04, branch, cells=12, method="general")
    assert np.array_equal(a["status"], b["status"])
    assert (a["status"] == st.OK).sum() > 20
    for name in VARIABLES:
        if name in ("status", "newton_iterations", "residual"):
            continue
        assert_allclose(b[name], a[name], rtol=1e-9, atol=1e-10, equal_nan=True, err_msg=name)


@pytest.mark.parametrize("boundary,spectrum,audit", [("paper", "dense", 0.0), ("paper", "tridiagonal", 0.3),
                                                     ("open", "dense", 0.3)])
def test_the_phase_locked_unit_at_minus_h_is_the_unit_at_h_bit_for_bit(boundary, spectrum, audit):
    """What lets a campaign compute a unit at -h as its mirror at +h (sweep.plan.Plan.mirror): on the
    phase-locked path every atlas variable at -h, the verdict's larger lattices and the audited points
    included, is bit for bit the one at +h (not only to round-off: the atlas is the same whichever of the
    two was computed). Both branches, a driven line crossing the s = -1 boundary and a |h| < Gamma one."""
    c1 = [0.3, 0.7]
    rng = np.random.default_rng(7)  # and three drives drawn at random (Gamma < h: a state exists)
    drives = [(0.05, 0.04), (0.03, 0.04)] + [(g + rng.uniform(0.001, 0.2), g) for g in rng.uniform(0.0, 0.1, 3)]
    for branch in (1, -1):
        for h, gamma in drives:
            kw = dict(cells=12, boundary=boundary, spectrum=spectrum, audit_fraction=audit)
            a = compute_unit(OMEGA, c1, h, gamma, branch, **kw)
            b = compute_unit(OMEGA, c1, -h, gamma, branch, **kw)
            for name in VARIABLES:
                assert np.array_equal(a[name], b[name], equal_nan=True), (name, branch, h)
            if h > gamma:
                assert (a["status"] == st.OK).sum() > 15, a["status"]
                if audit:
                    assert np.isfinite(a["spectrum_audit"]).any()
    assert (a["verdict"] != 0).any()


@pytest.mark.parametrize("branch", [1, -1])
@pytest.mark.parametrize("omega,c1,h,gamma", [(0.2, 0.4, 0.05, 0.04), (0.37, 0.6, 0.05, 0.04), (0.3, 0.5, 0.2, 0.1)])
def test_state_at_minus_h_is_i_times_the_state_at_h(omega, c1, h, gamma, branch):
    """psi(-h) = +-i psi(h) on the general path, and i psi(h) solves the full equation at -h."""
    a = solve_point(omega, c1, h, gamma, branch, cells=15, method="general")
    b = solve_point(omega, c1, -h, gamma, branch, cells=15, method="general")
    assert a.status == st.OK and b.status == st.OK
    # the map itself, independently of the solver at -h
    assert np.abs(stationary_residual(1j * a.psi, omega, c1, 1.0, gamma, -h)).max() < 1e-9
    assert np.abs(stationary_residual(a.psi, omega, c1, 1.0, gamma, -h)).max() > 1e-3  # h does enter F
    # and the solver at -h found that state (up to the overall sign psi -> -psi, also a symmetry)
    sign = 1.0 if abs(b.psi[0] - 1j * a.psi[0]) < abs(b.psi[0] + 1j * a.psi[0]) else -1.0
    assert_allclose(b.psi, sign * 1j * a.psi, atol=1e-8)
    assert np.abs(b.psi).max() > 0.05  # not the trivial state
    la, lb = a.spectrum.eigenvalues, b.spectrum.eigenvalues
    assert la.size == lb.size
    assert np.min(np.abs(la[:, None] - lb[None, :]), axis=1).max() < 1e-7
    assert np.min(np.abs(lb[:, None] - la[None, :]), axis=1).max() < 1e-7


@pytest.mark.parametrize("h,gamma,branch", [(0.05, 0.04, 1), (-0.05, 0.04, -1), (0.2, 0.1, 1), (0.0, 0.0, 1)])
@pytest.mark.parametrize("method", ["phase-locked", "general"])
def test_spectrum_is_symmetric_about_minus_gamma(h, gamma, branch, method):
    state = solve_point(0.3, 0.55, h, gamma, branch, cells=15, method=method)
    lam = state.spectrum.eigenvalues
    mirrored = -2 * gamma - lam  # lambda -> -2 Gamma - lambda (and conjugates: real matrix)
    dist = np.min(np.abs(mirrored[:, None] - lam[None, :]), axis=1)
    assert dist.max() < 1e-7


@pytest.mark.parametrize("method", ["phase-locked", "general"])
def test_residual_below_tolerance_at_every_ok_point(method):
    out = compute_unit(OMEGA, [0.2, 0.5, 0.7], 0.05, 0.04, -1, cells=15, method=method, tol=1e-10)
    ok = out["status"] == st.OK
    assert ok.sum() > 30
    assert np.all(out["residual"][ok] < 1e-10)
    assert np.all(np.isnan(out["power"][~ok]))


@pytest.mark.parametrize("method", ["phase-locked", "general"])
@pytest.mark.parametrize("c2", [2.0, 0.5])
def test_c2_scaling_identity(method, c2):
    """(c1, c2, omega, h, Gamma) -> (c1/c2, 1, omega/c2, h/c2, Gamma/c2): psi -> psi / sqrt(c2), P and lambda / c2.

    Dividing eq:stationary_system by c2 and writing psi = sqrt(c2) psi~ gives the same equation for psi~ with
    the scaled parameters; time scales by c2, so the spectrum does too. The only test with c2 != 1."""
    base = dict(omega=np.array([0.05, 0.2, 0.37, 0.5]), c1=0.6, h=0.05, gamma=0.04)
    for branch in (1, -1):
        ref = [solve_point(w, base["c1"], base["h"], base["gamma"], branch, cells=15, method=method)
               for w in base["omega"]]
        got = [solve_point(c2 * w, c2 * base["c1"], c2 * base["h"], c2 * base["gamma"], branch, cells=15, c2=c2,
                           method=method) for w in base["omega"]]
        assert sum(r.status == st.OK for r in ref) >= 3
        for r, g in zip(ref, got):
            assert g.status == r.status
            if r.status != st.OK:
                continue
            assert g.power == pytest.approx(c2 * r.power, rel=1e-9)
            assert_allclose(np.abs(g.psi), np.sqrt(c2) * np.abs(r.psi), atol=1e-9)
            assert g.localization == pytest.approx(r.localization, rel=1e-9)
            assert g.spectrum.leading.real == pytest.approx(c2 * r.spectrum.leading.real, rel=1e-6, abs=1e-9)
            assert abs(g.spectrum.leading.imag) == pytest.approx(c2 * abs(r.spectrum.leading.imag), rel=1e-6, abs=1e-9)
            lg, lr = g.spectrum.eigenvalues, c2 * r.spectrum.eigenvalues
            assert np.min(np.abs(lg[:, None] - lr[None, :]), axis=1).max() < 1e-7 * c2
    # and the atlas variables of a unit, through the same path a campaign takes
    a = compute_unit(base["omega"], [0.3, 0.6], 0.05, 0.04, -1, cells=12, method=method)
    b = compute_unit(c2 * base["omega"], [0.3 * c2, 0.6 * c2], 0.05 * c2, 0.04 * c2, -1, cells=12, c2=c2,
                     method=method)
    assert np.array_equal(a["status"], b["status"])
    for name, factor in [("power", c2), ("power_paper", c2), ("max_re_lambda", c2), ("leading_imag", c2),
                         ("edge_amplitude", np.sqrt(c2)), ("localization", 1.0)]:
        assert_allclose(b[name], factor * a[name], rtol=1e-6, atol=1e-9, equal_nan=True, err_msg=name)
