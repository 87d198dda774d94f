"""Time evolution of the reduced lattice (eq:ssh-pddnls): invariants, balance law, stationarity, growth."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.testing import assert_allclose
from scipy.integrate import cumulative_simpson

from sweep.simulate import fit_growth_rate, simulate
from workers.dynamics_reduced import (
    hamiltonian,
    integrate_reduced,
    power,
    power_source,
    reduced_rhs,
)
from workers.lattice import general_residual, make_lattice

LAT = make_lattice(6, 0.6)  # 11 sites


def _random_state(seed=1, scale=0.5):
    rng = np.random.default_rng(seed)
    return scale * (rng.standard_normal(LAT.sites) + 1j * rng.standard_normal(LAT.sites))


def test_rhs_is_minus_i_times_the_stationary_residual():
    """dpsi/dT = -i F(psi) with F the residual the Newton solver zeroes (eq:stationary_system)."""
    psi = _random_state()
    x = np.ravel(np.column_stack([psi.real, psi.imag]))
    f = general_residual(x, LAT, 0.37, 0.04, 0.05)
    assert_allclose(reduced_rhs(psi, LAT.kappa, 0.37, 0.04, 0.05), -1j * (f[0::2] + 1j * f[1::2]), atol=1e-14)


@pytest.mark.parametrize("integrator, tol", [("rk4", 1e-8), ("adaptive", 1e-9)])
def test_conservative_lattice_conserves_power_and_hamiltonian(integrator, tol):
    psi0 = _random_state()
    _, psi, _ = integrate_reduced(psi0, LAT.kappa, 0.37, 0.0, 0.0, 20.0, 201, integrator=integrator, dt=0.01)
    p = power(psi)
    h = hamiltonian(psi, LAT.kappa, 0.37, 0.0)
    assert np.max(np.abs(p - p[0])) / p[0] < tol
    assert np.max(np.abs(h - h[0])) / abs(h[0]) < tol
    # the state really moves: this is not a trivially conserved stationary state
    assert np.max(np.abs(psi[-1] - psi0)) > 0.1


def test_rk4_conservation_error_is_fourth_order():
    """The drift of P and H shrinks by about 2^4 when the RK4 step is halved."""
    psi0 = _random_state()
    drift = []
    for dt in (0.04, 0.02):
        _, psi, _ = integrate_reduced(psi0, LAT.kappa, 0.37, 0.0, 0.0, 20.0, 21, integrator="rk4", dt=dt)
        drift.append(np.max(np.abs(hamiltonian(psi, LAT.kappa, 0.37, 0.0) - hamiltonian(psi0, LAT.kappa, 0.37, 0.0))))
    assert 8 < drift[0] / drift[1] < 40


def test_drive_without_damping_conserves_hamiltonian_not_power():
    """Gamma = 0, h != 0: H (with its h Re psi^2 term) is conserved, P is not."""
    psi0 = _random_state()
    _, psi, _ = integrate_reduced(psi0, LAT.kappa, 0.37, 0.0, 0.05, 20.0, 201, integrator="adaptive")
    h = hamiltonian(psi, LAT.kappa, 0.37, 0.05)
    assert np.max(np.abs(h - h[0])) / abs(h[0]) < 1e-9
    p = power(psi)
    assert np.max(np.abs(p - p[0])) / p[0] > 1e-2


def test_power_balance_along_a_trajectory():
    """dP/dT = -2 Gamma P + 2 h sum Im(conj(psi)^2), derived from i dpsi/dT = F(psi).

    Integrated form: P(T) - P(0) = int_0^T source dT (Simpson on a fine output grid).
    The opposite sign of the drive term (or a factor 1 instead of 2) is far off.
    """
    gamma, h = 0.04, 0.05
    psi0 = _random_state(seed=3)
    times, psi, _ = integrate_reduced(psi0, LAT.kappa, 0.37, gamma, h, 10.0, 2001, integrator="adaptive")
    p = power(psi)
    src = power_source(psi, gamma, h)
    integral = cumulative_simpson(src, x=times, initial=0.0)
    assert_allclose(p - p[0], integral, atol=1e-8 * p[0])
    # pointwise: 2 Re sum conj(psi) dpsi/dT equals the source at every sample
    dp = np.array([2 * np.sum(np.real(np.conj(q) * reduced_rhs(q, LAT.kappa, 0.37, gamma, h))) for q in psi])
    assert_allclose(dp, src, atol=1e-13)
    # the alternatives are distinguishable on this trajectory
    wrong = cumulative_simpson(-2 * gamma * p - 2 * h * np.sum(np.imag(np.conj(psi) ** 2), axis=1), x=times, initial=0)
    assert np.max(np.abs(wrong - (p - p[0]))) > 1e-2 * p[0]
    drive_term = cumulative_simpson(2 * h * np.sum(np.imag(np.conj(psi) ** 2), axis=1), x=times, initial=0)
    assert np.max(np.abs(drive_term)) > 1e-2 * p[0]


STABLE = dict(omega=0.2, c1=0.4, h=-0.05, gamma=0.04, branch=-1, cells=10)  # max Re lambda = -0.039


@pytest.mark.parametrize("integrator, dt", [("rk4", 0.01), ("rk4", 0.05), ("adaptive", None)])
@pytest.mark.parametrize("params", [STABLE, dict(omega=0.37, c1=0.6, h=0.0, gamma=0.0, branch=1, cells=10)],
                         ids=["stable-driven", "conservative"])
def test_unperturbed_stationary_state_stays(params, integrator, dt):
    ds = simulate(model="reduced", **params, T=100.0, amplitude=0.0, integrator=integrator, dt=dt, samples=51)
    assert ds.attrs["stationary_residual"] < 1e-10
    assert float(ds["deviation"].max()) < 1e-8
    assert_allclose(ds["power"].values, ds.attrs["stationary_power"], rtol=1e-10)


@pytest.mark.parametrize(
    "params, T, integrator, pair",
    [
        (dict(omega=0.37, c1=0.6, h=0.05, gamma=0.04, branch=1), 80.0, "rk4", False),  # real lambda = 0.125
        (dict(omega=0.37, c1=0.6, h=0.05, gamma=0.04, branch=1, method="general"), 80.0, "rk4", False),
        (dict(omega=0.37, c1=0.6, h=0.0, gamma=0.0, branch=1), 200.0, "rk4", True),  # pair 0.042 +- 1.40 i
        (dict(omega=0.37, c1=0.6, h=-0.05, gamma=0.04, branch=-1), 300.0, "adaptive", True),  # 0.0196 +- 1.41 i
    ],
    ids=["real", "real-general-path", "complex-conservative", "complex-driven"],
)
def test_eigenmode_perturbation_grows_at_re_lambda(params, T, integrator, pair):
    ds = simulate(model="reduced", **params, cells=10, T=T, amplitude=1e-7, integrator=integrator, dt=0.02,
                  samples=401)
    lam = complex(ds.attrs["leading_eigenvalue_real"], ds.attrs["leading_eigenvalue_imag"])
    assert lam.real > 0
    assert (abs(lam.imag) > 1.0) if pair else (lam.imag == 0.0)
    rate, t0, t1 = fit_growth_rate(ds["T"].values, ds["deviation"].values, ceiling=1e-2)
    assert t1 - t0 > 0.8 * T  # the fit used (nearly) the whole linear regime
    assert rate == pytest.approx(lam.real, rel=0.05)


@pytest.mark.parametrize("perturb", ["eigenmode", "noise"])
def test_initial_perturbation_has_the_given_norm_and_is_seeded(perturb):
    kw = dict(model="reduced", omega=0.37, c1=0.6, h=0.05, gamma=0.04, branch=1, cells=4, T=0.1, samples=2,
              perturb=perturb, amplitude=3e-4)
    a = simulate(**kw, seed=5)
    assert float(a["deviation"][0]) == pytest.approx(3e-4, rel=1e-12)
    b = simulate(**kw, seed=5)
    c = simulate(**kw, seed=6)
    assert np.array_equal(a["psi_real"].values, b["psi_real"].values)
    same = np.array_equal(a["psi_real"].values[0], c["psi_real"].values[0])
    assert same == (perturb == "eigenmode")  # the seed only matters for noise
    if perturb == "eigenmode":  # along the leading eigenmode: the mode the state's linearization grows
        from workers.states import solve_point

        st = solve_point(0.37, 0.6, 0.05, 0.04, 1, cells=4)
        psi0 = a["psi_real"].values[0] + 1j * a["psi_imag"].values[0]
        assert_allclose(psi0, st.psi + 3e-4 * st.mode_psi(), atol=1e-15)
