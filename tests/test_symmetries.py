"""h -> -h on the same branch, the spectrum's mirror about Re lambda = -Gamma, residuals at ok points."""

import numpy as np
import pytest
from numpy.testing import assert_allclose

from workers import status as st
from workers.states import solve_point
from workers.unit import VARIABLES, compute_unit

OMEGA = np.linspace(-0.1, 0.6, 29)


@pytest.mark.parametrize("branch", [1, -1])
@pytest.mark.parametrize("method", ["phase-locked", "general"])
def test_sign_of_h_is_not_physics(branch, method):
    c1 = [0.3, 0.6]
    a = compute_unit(OMEGA, c1, 0.05, 0.04, branch, cells=12, method=method)
    b = compute_unit(OMEGA, c1, -0.05, 0.04, branch, cells=12, method=method)
    assert np.array_equal(a["status"], b["status"])
    assert (a["status"] == st.OK).sum() > 20
    for name in VARIABLES:
        if name in ("status", "newton_iterations", "residual"):
            continue
        assert_allclose(b[name], a[name], rtol=1e-9, atol=1e-10, equal_nan=True, err_msg=name)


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
