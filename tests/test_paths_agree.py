"""The phase-locked path (M x M) and the general path (2M x 2M) agree to round-off."""

import numpy as np
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as hs
from numpy.testing import assert_allclose

from workers import closed_forms as cf
from workers import status as st
from workers.states import solve_point

RTOL_POWER = 1e-9
ATOL_RE = 1e-8


def _both(omega, c1, h, gamma, branch, cells):
    a = solve_point(omega, c1, h, gamma, branch, cells=cells, method="phase-locked")
    b = solve_point(omega, c1, h, gamma, branch, cells=cells, method="general")
    return a, b


def _check(a, b):
    assert a.status == st.OK and b.status == st.OK, (a.message, b.message)
    assert_allclose(b.power, a.power, rtol=RTOL_POWER)
    assert abs(a.spectrum.max_re_lambda - b.spectrum.max_re_lambda) < ATOL_RE
    # the general state is the rotated real state
    assert_allclose(np.abs(b.psi), np.abs(a.psi), atol=1e-9)


@given(
    c1=hs.floats(0.1, 0.8),
    frac=hs.floats(0.02, 0.9),
    gamma=hs.sampled_from([0.0, 0.01, 0.04, 0.1]),
    excess=hs.floats(1e-3, 0.1),  # |h| = Gamma makes J_F singular (the two branches merge, lambda = 0)
    sign=hs.sampled_from([1, -1]),
    branch=hs.sampled_from([1, -1]),
    cells=hs.integers(6, 20),
)
@example(c1=0.6, frac=0.925, gamma=0.04, excess=0.01, sign=1, branch=1, cells=20)  # real eigenvalue (Fig. 4b)
@example(c1=0.6, frac=0.999, gamma=0.04, excess=0.01, sign=-1, branch=-1, cells=20)  # complex pair (Fig. 4c)
@example(c1=0.2, frac=0.3, gamma=0.04, excess=0.01, sign=1, branch=-1, cells=15)  # stable
@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
def test_paths_agree(c1, frac, gamma, excess, sign, branch, cells):
    h = sign * (gamma + excess)
    nu = frac * (1.0 - c1)  # inside the gap
    omega = float(cf.omega_of_nu(nu, h, gamma, branch))
    _check(*_both(omega, c1, h, gamma, branch, cells))


def test_the_agreement_covers_all_three_kinds():
    """Stable, exponential (real) and oscillatory (complex pair) points all agree."""
    kinds = set()
    for omega, c1, h, gamma, branch in [
        (0.37, 0.6, 0.05, 0.04, 1),
        (0.37, 0.6, -0.05, 0.04, -1),
        (0.37, 0.6, 0.0, 0.0, 1),
        (0.2, 0.2, 0.05, 0.04, -1),
    ]:
        a, b = _both(omega, c1, h, gamma, branch, 30)
        _check(a, b)
        lead = a.spectrum.leading
        kinds.add("stable" if lead.real < 1e-9 else "real" if abs(lead.imag) < 1e-9 else "complex")
        assert abs(abs(lead.imag) - abs(b.spectrum.leading.imag)) < 1e-6
    assert kinds == {"stable", "real", "complex"}
