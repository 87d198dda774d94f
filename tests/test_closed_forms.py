"""Zero-state spectrum of the finite lattice against the closed forms (eq:essential_spectrum, eq:edge_eigs_zero)."""

import numpy as np
import pytest
from numpy.testing import assert_allclose

from workers import closed_forms as cf
from workers.lattice import linearization_dense, make_lattice

CASES = [  # (omega, c1, h, gamma)
    (0.0, 0.6, 0.05, 0.04),
    (0.2, 0.3, 0.1, 0.0),
    (-0.1, 0.5, -0.07, 0.02),
    (0.37, 0.6, 0.0, 0.0),
    (0.5, 0.2, 0.6, 0.1),  # a drive strong enough to reach the bands
]


@pytest.mark.parametrize("omega,c1,h,gamma", CASES)
@pytest.mark.parametrize("boundary", ["paper", "open"])
def test_zero_state_spectrum_lies_on_the_bands(omega, c1, h, gamma, boundary):
    """L(0) = union over the eigenvalues e of K of -Gamma +- sqrt(h^2 - (omega - e)^2), with |e| on the
    bands [|c2 - c1|, c2 + c1] (eq:bulk_dispersion) except the edge modes, whose e = 0 gives eq:edge_eigs_zero."""
    lat = make_lattice(30, c1, 1.0, boundary)
    e = np.linalg.eigvalsh(lat.k_dense())
    lo, hi = cf.band_edges(c1, 1.0)
    edge = np.abs(e) < 1e-6
    assert edge.sum() == (1 if boundary == "paper" else 2)
    assert np.all((np.abs(e[~edge]) >= lo - 1e-12) & (np.abs(e[~edge]) <= hi + 1e-12))
    if boundary == "paper":
        assert np.abs(e[edge]).max() < 1e-13  # odd chiral chain: an exact zero mode
    lam = np.linalg.eigvals(linearization_dense(np.zeros(2 * lat.sites), lat, omega, gamma, h))
    root = np.sqrt(h * h - (omega - e) ** 2 + 0j)
    predicted = np.concatenate([-gamma + root, -gamma - root])
    # each eigenvalue of L(0) is on the closed form (coalescing pairs near |omega - e| = |h| are sqrt(eps) sensitive)
    dist = np.min(np.abs(lam[:, None] - predicted[None, :]), axis=1)
    assert dist.max() < 1e-6
    dist_back = np.min(np.abs(predicted[:, None] - lam[None, :]), axis=1)
    assert dist_back.max() < 1e-6
    for value in cf.edge_eigenvalues_zero(omega, h, gamma):
        assert np.min(np.abs(lam - value)) < 1e-6


@pytest.mark.parametrize("omega,c1,h,gamma", CASES)
def test_finite_spectrum_is_the_essential_spectrum_at_the_lattice_wavenumbers(omega, c1, h, gamma):
    """The paper's chain (b_0 = b_N = 0, 2N - 1 sites) has the bulk eigenvalues e = +-|c1 + c2 e^{ik}| at exactly
    k_j = pi j / N, j = 1..N-1 (a sine ansatz vanishing at b_0 and b_N), plus the zero mode. So every eigenvalue of
    L(0) off the edge pair is a point of eq:essential_spectrum at some k_j, and each k_j gives four of them."""
    cells = 100
    lat = make_lattice(cells, c1, 1.0, "paper")
    e = np.linalg.eigvalsh(lat.k_dense())
    k = np.pi * np.arange(1, cells) / cells
    ck = np.abs(c1 + np.exp(1j * k))
    assert_allclose(np.sort(e), np.sort(np.concatenate([ck, -ck, [0.0]])), atol=1e-12)
    lam = np.linalg.eigvals(linearization_dense(np.zeros(2 * lat.sites), lat, omega, gamma, h))
    bands = cf.essential_spectrum(omega, c1, 1.0, h, gamma, k=k).ravel()
    predicted = np.concatenate([bands, cf.edge_eigenvalues_zero(omega, h, gamma)])
    assert predicted.size == lam.size
    # both ways, to the sqrt(round-off) sensitivity of coalescing pairs (|omega - e| = |h|)
    assert np.min(np.abs(predicted[:, None] - lam[None, :]), axis=1).max() < 1e-6
    assert np.min(np.abs(lam[:, None] - predicted[None, :]), axis=1).max() < 1e-6
    # each band point is on the line Re lambda = -Gamma or on the real segment |lambda + Gamma| <= |h|
    on_line = np.abs(bands.real + gamma) < 1e-12
    on_segment = (np.abs(bands.imag) < 1e-12) & (np.abs(bands.real + gamma) <= abs(h) + 1e-12)
    assert np.all(on_line | on_segment)


def test_zeta_is_the_paper_phase_up_to_sign():
    """The exact rotation zeta_s and the paper's tau_s phase (eq:zeta_s) are the same direction."""
    for h, gamma in [(0.05, 0.04), (-0.05, 0.04), (0.3, 0.1), (0.1, 0.0)]:
        for s in (1, -1):
            z, zp = cf.zeta(h, gamma, s), cf.paper_zeta(h, gamma, s)
            assert abs(abs(z) - 1) < 1e-14
            assert_allclose(np.conj(z) ** 2, (s * cf.chi(h, gamma) + 1j * gamma) / h, atol=1e-14)
            assert min(abs(z - zp), abs(z + zp)) < 1e-12


def test_phase_locked_rotation_solves_the_damped_problem():
    """-i Gamma psi + h conj(psi) = s chi psi for psi = zeta_s phi, phi real (PHYSICS.md section 2)."""
    rng = np.random.default_rng(0)
    phi = rng.standard_normal(7)
    for h, gamma, s in [(0.05, 0.04, 1), (0.05, 0.04, -1), (-0.2, 0.1, 1)]:
        psi = cf.zeta(h, gamma, s) * phi
        assert_allclose(-1j * gamma * psi + h * np.conj(psi), s * cf.chi(h, gamma) * psi, atol=1e-14)


def test_paper_decay_factor_limits():
    c1, c2 = 0.6, 1.0
    assert_allclose(cf.paper_decay_factor(1e-8, c1, c2), c1 / c2, rtol=1e-8)
    # eq:L_relation holds on the root
    nu = 0.2
    ls = cf.paper_decay_factor(nu, c1, c2)
    assert_allclose((c2 - c1 * ls) * (c2 - c1 / ls), nu * nu, rtol=1e-12)
    assert np.isnan(cf.paper_decay_factor(0.45, c1, c2))  # outside |nu| < c2 - c1
    assert np.isnan(cf.paper_power(-0.1, c1, c2))
