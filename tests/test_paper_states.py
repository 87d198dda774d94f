"""The paper's representative states (omega = 0.37, c1 = 0.6, c2 = 1; its Fig. 4) and Ma & Susanto (2021).

Reference values: the finite-size table of PHYSICS.md section 5 (max Re lambda at N = 50 cells), an
independent linearization built here by finite differences of eq:stationary_system, and Ma & Susanto's
stability threshold c1 ~ 0.35 of the conservative edge soliton (c2 = 1), located by a scan in c1 in which
an instability counts as the soliton's own only when its growth rate does not fall with the lattice size.
"""

import numpy as np
import pytest

from workers import status as st
from workers.states import solve_line, solve_point


def fd_linearization(psi, omega, c1, c2, gamma, h, step=1e-7):
    """L of eq:linear_stability_problem by central differences of i dpsi/dT = F(psi), from the equation alone."""
    m = psi.size
    kappa = np.where(np.arange(m - 1) % 2 == 0, c1, c2)

    def rhs(z):  # (du/dT, dv/dT) = (Im F, -Re F), interleaved
        p = z[0::2] + 1j * z[1::2]
        kp = np.zeros_like(p)
        kp[:-1] += kappa * p[1:]
        kp[1:] += kappa * p[:-1]
        f = kp + np.abs(p) ** 2 * p - (omega + 1j * gamma) * p + h * np.conj(p)
        out = np.empty(2 * m)
        out[0::2], out[1::2] = f.imag, -f.real
        return out

    z0 = np.empty(2 * m)
    z0[0::2], z0[1::2] = psi.real, psi.imag
    lin = np.empty((2 * m, 2 * m))
    for j in range(2 * m):
        e = np.zeros(2 * m)
        e[j] = step
        lin[:, j] = (rhs(z0 + e) - rhs(z0 - e)) / (2 * step)
    return lin


def _leading(lam):
    return lam[np.argmax(lam.real)]


def test_fig4_conservative_state_has_an_oscillatory_instability():
    """PHYSICS.md section 5: (0.37, 0.6) conservative, max Re lambda = 3.753e-2 at N = 50: a real edge instability."""
    s = solve_point(0.37, 0.6, 0.0, 0.0, 1, cells=50)
    lead = s.spectrum.leading
    assert s.status == st.OK
    assert lead.real == pytest.approx(3.753e-2, rel=2e-3)
    assert abs(lead.imag) > 0.1  # a complex quartet: oscillatory
    assert s.localization > 0.8  # still an edge state


def test_fig4_branch_plus_has_a_real_positive_eigenvalue():
    """Fig. 4(b): exponential instability. The leading eigenvalue is checked against an eigen-solve of a
    finite-difference linearization of the residual written out above (no code of the package)."""
    s = solve_point(0.37, 0.6, 0.05, 0.04, 1, cells=50)
    lam = np.linalg.eigvals(fd_linearization(s.psi, 0.37, 0.6, 1.0, 0.04, 0.05))
    ref = _leading(lam)
    assert abs(ref.imag) < 1e-6 and ref.real > 0.04  # real and positive, well above the damping
    lead = s.spectrum.leading
    assert lead.real == pytest.approx(ref.real, abs=1e-6)
    assert abs(lead.imag) < 1e-9
    # the spectrum of a real matrix minus -Gamma is Hamiltonian: its mirror partner -2 Gamma - lambda exists
    assert np.min(np.abs(lam - (-0.08 - ref.real))) < 1e-6
    assert s.spectrum.mode_localization > 0.9


def test_fig4_branch_minus_is_a_much_weaker_complex_pair():
    """PHYSICS.md section 5: (0.37, 0.6, 0.04, 0.05, -1) has max Re lambda = 8.42e-3 at N = 50, oscillatory.

    The state at h = -0.05 is the one at +0.05 times i (section 3), so this is Fig. 4(c)."""
    plus = solve_point(0.37, 0.6, 0.05, 0.04, 1, cells=50)
    minus = solve_point(0.37, 0.6, -0.05, 0.04, -1, cells=50)
    lead = minus.spectrum.leading
    assert lead.real == pytest.approx(8.42e-3, rel=3e-3)
    assert abs(lead.imag) > 0.1
    ref = _leading(np.linalg.eigvals(fd_linearization(minus.psi, 0.37, 0.6, 1.0, 0.04, -0.05)))
    assert lead.real == pytest.approx(ref.real, abs=1e-6) and abs(lead.imag) == pytest.approx(abs(ref.imag), abs=1e-6)
    assert plus.spectrum.leading.real > 5 * lead.real


def _growth(c1, cells):
    """Max Re lambda and its eigenmode's localization over the whole gap 0 < omega < c2 - c1 (conservative)."""
    omega = np.linspace(0.01, 1.0 - c1 - 0.01, 30)
    a = solve_line(omega, c1, 0.0, 0.0, 1, cells=cells).arrays
    assert (a["status"] == st.OK).all()
    j = int(np.nanargmax(a["max_re_lambda"]))
    return a["max_re_lambda"][j], a["mode_localization"][j], a["leading_imag"][j]


@pytest.mark.slow
def test_ma_susanto_threshold_is_bracketed_by_a_scan_in_c1():
    """Ma & Susanto (2021): the conservative edge soliton is stable for c1 below about 0.35 (c2 = 1).

    On a finite lattice, bulk bands make small oscillatory instabilities that halve per doubling of N
    (PHYSICS.md section 5); the soliton's own instability has a growth rate that does not depend on N.
    So for each c1 the growth rate at N = 40 and N = 80 is compared: below the threshold it falls by
    about 2 (finite size), above it stays (a converged edge instability)."""
    below = [0.25, 0.3]
    above = [0.4, 0.45]
    for c1 in below:
        g40, _, _ = _growth(c1, 40)
        g80, _, _ = _growth(c1, 80)
        assert g80 < 1e-3, c1
        assert g80 / g40 < 0.65, (c1, g40, g80)  # falls with N: not the soliton's
    for c1 in above:
        g40, _, _ = _growth(c1, 40)
        g80, loc, imag = _growth(c1, 80)
        assert g80 > 5e-3, c1
        assert 0.9 < g80 / g40 < 1.1, (c1, g40, g80)  # converged in N: the soliton's own
        assert loc > 0.5 and imag > 1e-3  # edge-localized, oscillatory (a complex quartet)
