"""Onset of the edge branch: no nontrivial edge state below nu = 0, and the exact slope above it."""

import numpy as np
import pytest
from numpy.testing import assert_allclose

from workers import closed_forms as cf
from workers import status as st
from workers.lattice import make_lattice
from workers.newton import banded_solver, newton
from workers.problems import PhaseLockedProblem
from workers.states import solve_line


@pytest.mark.parametrize("c1", [0.1, 0.3, 0.6, 0.8])
def test_onset_slope_is_exact(c1):
    nu = 1e-3
    line = solve_line([nu], c1, 0.0, 0.0, 1, cells=60)
    assert line.arrays["status"][0] == st.OK
    slope = line.arrays["power"][0] / nu
    assert_allclose(slope, cf.onset_slope(c1, 1.0), rtol=1e-2)


@pytest.mark.parametrize("c1", [0.3, 0.6])
def test_paper_approximation_misses_the_slope_by_one_plus_rho_squared(c1):
    """The paper's eq:power_edge_approx has slope c2^2/(c2^2 - c1^2): low by 1/(1 + rho^2) at onset."""
    nu = 1e-4
    paper = float(cf.paper_power(nu, c1, 1.0))
    assert_allclose(paper / nu, 1.0 / (1.0 - c1 * c1), rtol=1e-3)
    line = solve_line([nu], c1, 0.0, 0.0, 1, cells=60)
    assert_allclose(paper / line.arrays["power"][0], 1.0 / (1.0 + c1 * c1), rtol=2e-3)


@pytest.mark.parametrize("h,gamma,branch", [(0.05, 0.04, 1), (0.05, 0.04, -1), (-0.05, 0.04, -1)])
def test_driven_damped_onset_at_s_chi(h, gamma, branch):
    chi = cf.chi(h, gamma)
    onset = branch * chi
    omega = onset + np.array([-0.01, -1e-9, 1e-3])
    line = solve_line(omega, 0.6, h, gamma, branch, cells=40)
    assert list(line.arrays["status"]) == [st.BELOW_ONSET, st.BELOW_ONSET, st.OK]
    assert np.isnan(line.arrays["power"][:2]).all()
    assert_allclose(line.arrays["power"][2] / 1e-3, cf.onset_slope(0.6, 1.0), rtol=1e-2)


def test_below_onset_newton_falls_onto_the_trivial_state():
    """From the onset profile at nu < 0 Newton finds only psi = 0: the edge branch ends at nu = 0."""
    lat = make_lattice(40, 0.5, 1.0)
    prob = PhaseLockedProblem(lat)
    for nu in (-1e-3, -5e-3, -2e-2):
        guess = cf.onset_profile(abs(nu), lat.sites, 0.5, 1.0)
        r = newton(lambda x, nu=nu: prob.residual(x, nu), lambda x, nu=nu: prob.jacobian(x, nu), banded_solver(1, 1),
                   guess)
        assert r.converged
        assert np.sum(r.x**2) < 1e-20


def test_power_vanishes_linearly_toward_onset():
    nus = np.array([1e-4, 1e-3, 4e-3])
    line = solve_line(nus, 0.4, 0.0, 0.0, 1, cells=50)
    ratio = line.arrays["power"] / nus
    assert np.all(np.diff(ratio) > 0)  # P/nu -> slope from above as nu -> 0+
    assert_allclose(ratio[0], cf.onset_slope(0.4, 1.0), rtol=2e-4)


def test_status_for_points_without_states():
    omega = np.linspace(0.0, 0.5, 5)
    assert set(solve_line(omega, 1.0, 0.05, 0.04, 1, cells=10).arrays["status"]) == {st.NOT_TOPOLOGICAL}
    assert set(solve_line(omega, 1.2, 0.05, 0.04, 1, cells=10).arrays["status"]) == {st.NOT_TOPOLOGICAL}
    assert set(solve_line(omega, 0.5, 0.03, 0.04, 1, cells=10).arrays["status"]) == {st.NO_PHASE_LOCKED}
    line = solve_line(omega, 0.5, 0.03, 0.04, 1, cells=10)
    assert np.isnan(line.arrays["power"]).all() and np.isnan(line.arrays["max_re_lambda"]).all()
