"""Lattice operators against finite differences and the paper's boundary conventions."""

import numpy as np
import pytest
from numpy.testing import assert_allclose

from workers.lattice import (
    banded_to_dense,
    general_jacobian_dense,
    general_residual,
    linearization_banded,
    linearization_dense,
    make_lattice,
    phase_locked_jacobian_banded,
    phase_locked_residual,
)


def test_couplings_and_sites():
    paper = make_lattice(4, 0.3, 1.0, "paper")
    assert paper.sites == 7 and list(paper.kappa) == [0.3, 1.0, 0.3, 1.0, 0.3, 1.0]
    open_ = make_lattice(4, 0.3, 1.0, "open")
    assert open_.sites == 8 and list(open_.kappa) == [0.3, 1.0, 0.3, 1.0, 0.3, 1.0, 0.3]
    with pytest.raises(ValueError, match="boundary"):
        make_lattice(4, 0.3, 1.0, "ring")


def _fd(f, x, eps=1e-7):
    return np.column_stack([(f(x + eps * e) - f(x - eps * e)) / (2 * eps) for e in np.eye(x.size)])


@pytest.mark.parametrize("boundary", ["paper", "open"])
def test_general_jacobian_is_the_derivative_of_the_residual(boundary):
    lat = make_lattice(5, 0.4, 1.0, boundary)
    rng = np.random.default_rng(1)
    x = rng.standard_normal(2 * lat.sites) * 0.5
    args = (lat, 0.3, 0.04, -0.07)
    assert_allclose(general_jacobian_dense(x, *args), _fd(lambda y: general_residual(y, *args), x), atol=1e-7)


def test_linearization_is_the_derivative_of_the_flow():
    """L = S J_F is the Jacobian of d(u, v)/dT = (Im F, -Re F), i.e. of i dpsi/dT = F(psi)."""
    lat = make_lattice(4, 0.6, 1.0)
    rng = np.random.default_rng(2)
    x = rng.standard_normal(2 * lat.sites) * 0.5
    args = (lat, 0.37, 0.04, 0.05)

    def flow(y):
        f = general_residual(y, *args)
        psi_dot = -1j * (f[0::2] + 1j * f[1::2])
        out = np.empty_like(y)
        out[0::2], out[1::2] = psi_dot.real, psi_dot.imag
        return out

    lin = linearization_dense(x, *args)
    assert_allclose(lin, _fd(flow, x), atol=1e-7)
    assert_allclose(banded_to_dense(linearization_banded(x, *args), 3, 3), lin, atol=0)


def test_phase_locked_jacobian():
    lat = make_lattice(6, 0.5, 1.0)
    phi = np.random.default_rng(3).standard_normal(lat.sites)
    dense = banded_to_dense(phase_locked_jacobian_banded(phi, lat, 0.2), 1, 1)
    assert_allclose(dense, _fd(lambda y: phase_locked_residual(y, lat, 0.2), phi), atol=1e-7)
