"""The Klein–Gordon pendulum chain (eq:nondim): the kernel, the walls, the reduction and the time scale."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.testing import assert_allclose
from scipy.integrate import solve_ivp

from sweep.simulate import simulate, summary
from workers import dynamics_kg as kg
from workers.lattice import make_lattice


@pytest.mark.parametrize("boundary", ["paper", "open"])
def test_walls_make_the_onsite_laplacian_uniform(boundary):
    """Wall springs c2 (left) and c1 / c2 (right): -(c1 + c2) on the diagonal at every site."""
    lat = make_lattice(5, 0.3, 1.0, boundary)
    p = kg.kg_parameters(lat, 0.1, 0.2, 0.0, 0.0)
    assert_allclose(p.diag, -(0.3 + 1.0), rtol=0, atol=1e-15)
    # one displaced end site: the force is the wall spring plus the first bond (plus the full sine)
    u = np.zeros(lat.sites)
    u[-1] = 0.3
    f = kg.kg_force(u, np.zeros_like(u), 0.0, p)
    assert f[-1] == pytest.approx(-np.sin(0.3) - 0.01 * 1.3 * 0.3, rel=1e-14)
    assert f[-2] == pytest.approx(0.01 * lat.kappa[-1] * 0.3, rel=1e-14)


@pytest.mark.parametrize("boundary", ["paper", "open"])
@pytest.mark.parametrize("c2", [2.0, 0.5])
def test_c2_scaling_is_an_identity_of_the_chain(boundary, c2):
    """eq:nondim depends on (eps, c1, c2, omega, h, Gamma) only through eps^2 c1, eps^2 c2, eps^2 Delta, eps^2 h and
    eps^2 Gamma (Delta = omega - c1 - c2, the wall springs c2 and c1 or c2), so the chain at (eps, c1, c2, omega, h,
    Gamma) is the chain at (eps sqrt(c2), c1/c2, 1, omega/c2, h/c2, Gamma/c2), and the same initial data give the
    same u(t): the reduced model's c2 scaling (psi ~ sqrt(c2), T ~ 1/c2) seen from the pendulums."""
    eps, c1, omega, gamma, h = 0.05, 0.6, 0.37, 0.04, 0.05
    a = kg.kg_parameters(make_lattice(6, c1 * c2, c2, boundary), eps, omega * c2, gamma * c2, h * c2)
    b = kg.kg_parameters(make_lattice(6, c1, 1.0, boundary), eps * np.sqrt(c2), omega, gamma, h)
    assert a.drive_frequency == pytest.approx(b.drive_frequency, rel=1e-14)
    assert_allclose(a.eps2 * a.diag, b.eps2 * b.diag, rtol=1e-14)
    rng = np.random.default_rng(3)
    for t in (0.0, 1.3, 40.0):
        u, v = 0.1 * rng.standard_normal(a.diag.size), 0.1 * rng.standard_normal(a.diag.size)
        assert_allclose(kg.kg_force(u, v, t, a), kg.kg_force(u, v, t, b), rtol=1e-12, atol=1e-15)
    # through the compiled kernel, and the envelope read back in each model's own units
    u0, v0 = 0.05 * rng.standard_normal(a.diag.size), 0.05 * rng.standard_normal(a.diag.size)
    ta, ua, va, _ = kg.integrate_kg(u0, v0, a, 400.0, 9)
    tb, ub, vb, _ = kg.integrate_kg(u0, v0, b, 400.0, 9)
    assert_allclose(ua, ub, rtol=0, atol=1e-12)
    assert_allclose(va, vb, rtol=0, atol=1e-12)
    assert_allclose(kg.demodulate(ua, va, ta, a), np.sqrt(c2) * kg.demodulate(ub, vb, tb, b), atol=1e-9)


def test_drive_frequency_and_time_scale():
    lat = make_lattice(5, 0.6)
    p = kg.kg_parameters(lat, 0.02, 0.37, 0.04, 0.05)
    delta = 0.37 - 0.6 - 1.0
    assert p.drive_frequency == pytest.approx(2 - 0.02**2 * delta, rel=1e-15)
    assert p.carrier == pytest.approx(1 - 0.02**2 * delta / 2, rel=1e-15)


def test_saba_coefficients_are_consistent():
    for n in (1, 2, 3, 4):
        c, d = kg.saba_coefficients(n)
        assert c.sum() == pytest.approx(1.0, abs=1e-15) and d.sum() == pytest.approx(1.0, abs=1e-15)
        assert_allclose(c, c[::-1], atol=1e-15)  # symmetric, hence time-reversible
    c, d = kg.saba_coefficients(2)
    assert_allclose(c, [0.5 - np.sqrt(3) / 6, np.sqrt(3) / 3, 0.5 - np.sqrt(3) / 6], atol=1e-15)  # Laskar-Robutel


def test_series_of_the_sine_is_exact_to_round_off():
    """The kernel sums u - sin u as a series for |u| <= SERIES_MAX (np.sin beyond): the full sine,
    against the series in exact rational arithmetic (14 terms: the remainder is below 1e-30)."""
    from fractions import Fraction
    from math import factorial

    u = np.linspace(-kg.SERIES_MAX, kg.SERIES_MAX, 401)
    x2 = u * u
    p = np.zeros_like(u)
    for c in kg._SERIES[::-1]:
        p = p * x2 + c
    series = u * x2 * p
    exact = np.array([float(sum(Fraction(-1) ** k * Fraction(x) ** (2 * k + 3) / factorial(2 * k + 3)
                                for k in range(14))) for x in u])
    assert np.all(np.abs(series - exact) <= 4e-16 * np.abs(exact))
    assert_allclose(u - series, np.sin(u), rtol=0, atol=2e-16)


def test_kernel_solves_eq_nondim_against_dop853():
    """Large, non-perturbative data (the full sine matters), damping, drive, open chain: the compiled
    splitting converges at second order to DOP853 at tight tolerance on the same right-hand side."""
    lat = make_lattice(4, 0.6, 1.0, "open")
    p = kg.kg_parameters(lat, 0.1, 0.3, 0.2, 0.3)
    rng = np.random.default_rng(0)
    u0, v0 = 0.8 * rng.standard_normal(lat.sites), 0.5 * rng.standard_normal(lat.sites)
    m, t_end = lat.sites, 300.0
    t = np.linspace(0, t_end, 31)
    sol = solve_ivp(lambda tt, y: np.concatenate([y[m:], kg.kg_force(y[:m], y[m:], tt, p)]), (0, t_end),
                    np.concatenate([u0, v0]), method="DOP853", rtol=1e-12, atol=1e-13, t_eval=t)
    errors = []
    for dt in (0.02, 0.01):
        tt, u, v, info = kg.integrate_kg(u0, v0, p, t_end, 31, dt=dt, order=2)
        assert_allclose(tt, t, rtol=1e-14)
        errors.append(max(np.abs(u - sol.y[:m].T).max(), np.abs(v - sol.y[m:].T).max()))
    assert errors[1] < 5e-5
    assert 3.0 < errors[0] / errors[1] < 5.0


def test_demodulation_of_a_phase_locked_oscillation():
    """u = 2 sqrt(2) eps Re(psi e^{i Omega t / 2}) demodulates to the constant psi."""
    lat = make_lattice(3, 0.5)
    p = kg.kg_parameters(lat, 0.05, 0.2, 0.0, 0.0)
    psi = np.array([0.3 + 0.2j, -0.1j, 0.05, 0.0, 0.01 - 0.02j])
    w = p.carrier
    t = np.linspace(0, 50, 7)[:, None]
    z = 2 * np.sqrt(2) * 0.05 * psi * np.exp(1j * w * t)
    assert_allclose(kg.demodulate(z.real, -w * z.imag, t[:, 0], p), np.broadcast_to(psi, z.shape), atol=1e-14)
    # the initial data of PHYSICS.md section 6
    u0, v0 = kg.initial_condition(psi, 0.05)
    assert_allclose(u0 + 1j * v0, 2 * np.sqrt(2) * 0.05 * np.conj(psi), atol=1e-16)


STABLE = dict(omega=0.2, c1=0.4, h=-0.05, gamma=0.04, branch=-1, cells=10)  # max Re lambda = -0.039


def test_stable_phase_locked_state_keeps_envelope_and_oscillates_at_half_drive():
    """eps = 0.05, T = 20 (t = 16000): the envelope stays within 1 % and u_1 oscillates at Omega / 2,
    not at the pendulum's 1 (nor at 1 - eps^2 Delta, which T = eps^2 t would give)."""
    eps = 0.05
    ds = simulate(model="kg", **STABLE, eps=eps, T=20.0, amplitude=0.0, samples=32001, reference=False)
    assert_allclose(ds["t"].values, 2 * ds["T"].values / eps**2, rtol=1e-12)
    a0 = np.abs(ds["stationary_real"].values + 1j * ds["stationary_imag"].values)
    amp = ds["amplitude"].values
    assert np.max(np.abs(amp[:, 0] - a0[0])) / a0[0] < 0.01
    assert np.max(np.abs(amp - a0)) / a0.max() < 0.01
    # frequency of u_1 from its zero crossings over the whole run
    u, t = ds["u"].values[:, 0], ds["t"].values
    i = np.flatnonzero(np.sign(u[:-1]) * np.sign(u[1:]) < 0)
    crossings = t[i] - u[i] * (t[i + 1] - t[i]) / (u[i + 1] - u[i])
    frequency = np.pi * (crossings.size - 1) / (crossings[-1] - crossings[0])
    half_drive = ds.attrs["carrier_frequency"]
    delta = STABLE["omega"] - STABLE["c1"] - 1.0
    assert abs(frequency - half_drive) < 1e-5
    assert abs(half_drive - 1.0) == pytest.approx(eps**2 * abs(delta) / 2)  # 1.5e-3: the test resolves it


@pytest.mark.parametrize("sign", [1, -1])
def test_chain_follows_the_reduced_model(sign, monkeypatch):
    """Same perturbed unstable state in both models, through the growth of its instability: the amplitudes
    agree to O(eps^2). The constant depends on the direction of the perturbation: along +e (the eigenmode with
    its largest component real positive) the state heads for collapse and the models differ by 12.5 % at
    eps = 0.1 and 3.6 % at eps = 0.05 of the largest amplitude; along -e by 1.3 % and 0.4 %. Both shrink 4x
    per halved eps; the bound is 20 eps^2."""
    from workers.states import EdgeState

    mode_psi = EdgeState.mode_psi
    monkeypatch.setattr(EdgeState, "mode_psi", lambda self: sign * mode_psi(self))
    params = dict(omega=0.37, c1=0.6, h=0.05, gamma=0.04, branch=1, cells=10, T=30.0, amplitude=1e-2, samples=61)
    red = simulate(model="reduced", **params)
    grown = float(red["deviation"][-1] / red["deviation"][0])
    assert grown > 20  # e^{0.125 * 30}: the state has visibly moved
    scale = float(red["amplitude"].max())
    diff = []
    for eps in (0.1, 0.05):
        chain = simulate(model="kg", eps=eps, reference=False, **params)
        assert_allclose(chain["T"].values, red["T"].values, rtol=1e-12)
        diff.append(np.max(np.abs(chain["amplitude"].values - red["amplitude"].values)) / scale)
    assert diff[1] < 20 * 0.05**2
    assert 2.5 < diff[0] / diff[1] < 5.5  # O(eps^2): a factor 4 for eps halved


@pytest.mark.parametrize("eps", [0.05, 0.03])
def test_perturbation_grows_at_eps2_re_lambda_over_two(eps):
    """An unstable state (real lambda = 0.125): the difference to the unperturbed chain grows at
    eps^2 Re lambda / 2 per unit t (T = eps^2 t / 2), within 10 %."""
    ds = simulate(model="kg", omega=0.37, c1=0.6, h=0.05, gamma=0.04, branch=1, cells=10, eps=eps, T=50.0,
                  amplitude=1e-5, samples=201)
    s = summary(ds)
    lam = s["leading_eigenvalue"][0]
    assert s["growth_rate_predicted_per_t"] == pytest.approx(eps**2 * lam / 2, rel=1e-14)
    assert s["fit_window"][1] - s["fit_window"][0] > 12.0  # a growth by e^{1.5} or more
    # the issue asks for 10 %; measured: -0.8 % at eps = 0.05, -0.5 % at eps = 0.03
    assert s["growth_rate_fitted_per_t"] == pytest.approx(eps**2 * lam / 2, rel=0.03)
    # the paper's T = eps^2 t (without the 1/2) would predict twice this rate
    assert s["growth_rate_fitted_per_t"] < 0.75 * eps**2 * lam
