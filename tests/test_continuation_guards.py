"""The continuation's two ways of stopping short, produced for real: a branch that ends at a fold
(``branch_ended``) and a step that lands on another branch (rejected as a jump).

The SSH edge branch of the cubic lattice has no fold in nu (scanned: c1 = 0.1 ... 0.95, 2 ... 50 cells, nu up to 4,
both boundaries), so the fold comes from a cubic-quintic lattice, K phi + phi^3 - g phi^5 - nu phi = 0, a
problem through the same protocol that ``solve_line`` runs on the same SSH couplings. Its fold is located
independently, by following the branch in the edge amplitude phi_1 (which grows monotonically through the fold) and
taking the largest nu. The jump needs two branches within one step: two circles in the (x, p) plane, one folding
at p = 1 just before a target that only the other one reaches.
"""

from __future__ import annotations

import functools

import numpy as np
import pytest
from numpy.testing import assert_allclose

from workers import status as st
from workers.continuation import Continuation, Settings
from workers.lattice import make_lattice
from workers.problems import PhaseLockedProblem

QUINTIC = 1.0  # g: the fold of a single site, nu = a^2 - g a^4, is at nu = 1 / (4 g)


class QuinticProblem(PhaseLockedProblem):
    """K phi + phi^3 - g phi^5 - nu phi = 0 on the SSH chain: the edge branch folds near nu = 1/(4 g)."""

    def residual(self, x, p):
        return super().residual(x, p) - QUINTIC * x**5

    def jacobian(self, x, p):
        ab = super().jacobian(x, p)
        ab[1] -= 5 * QUINTIC * x**4  # the diagonal of the (1, 1) banded storage
        return ab


def fold_by_amplitude(cells: int, c1: float, c2: float = 1.0) -> float:
    """The largest nu on the quintic edge branch, followed in a = phi_1 (unknowns phi_2..M and nu; dense Newton)."""
    lat = make_lattice(cells, c1, c2)
    m = lat.sites
    k = np.diag(lat.kappa, 1) + np.diag(lat.kappa, -1)
    phi = np.zeros(m)
    phi[0::2] = (-c1 / c2) ** np.arange((m + 1) // 2)  # the linear edge mode
    amps = np.linspace(0.02, 1.1, 1081)
    phi, nu, nus = phi * amps[0], 0.0, []
    for a in amps:
        y = np.concatenate([phi[1:] * a / phi[0], [nu]])
        for _ in range(50):
            ph, n = np.concatenate([[a], y[:-1]]), y[-1]
            f = k @ ph + ph**3 - QUINTIC * ph**5 - n * ph
            jac = k + np.diag(3 * ph**2 - 5 * QUINTIC * ph**4 - n)
            dy = np.linalg.solve(np.column_stack([jac[:, 1:], -ph]), -f)
            y += dy
            if np.max(np.abs(dy)) < 1e-13:
                break
        else:
            raise AssertionError(f"the amplitude continuation did not converge at a = {a}")
        phi, nu = np.concatenate([[a], y[:-1]]), y[-1]
        nus.append(nu)
    nus = np.array(nus)
    i = int(np.argmax(nus))
    assert 0 < i < amps.size - 1, "the fold lies inside the amplitude scan"
    return float(nus[i])  # to O(da^2 nu''): below 1e-6 here


@pytest.mark.parametrize("c1", [0.3, 0.5])
def test_a_branch_that_folds_back_is_branch_ended_beyond_its_fold(monkeypatch, c1):
    import workers.states as ws

    cells = 10
    nu_fold = fold_by_amplitude(cells, c1)
    assert 0.15 < nu_fold < 0.3  # near the single site's 1/(4 g) = 0.25, shifted by the coupling
    monkeypatch.setattr(ws, "PhaseLockedProblem", QuinticProblem)
    # (Gamma, h) = (0.04, 0.05), branch -1: nu = omega + chi, chi = 0.03
    chi = 0.03
    nu = np.linspace(0.01, 0.5, 50)
    line = ws.solve_line(nu - chi, c1, 0.05, 0.04, -1, cells=cells, with_mode=False)
    status = line.arrays["status"]
    rep = line.report
    assert "turned back" in rep.reason, rep.reason
    # the fold is detected at the first accepted step past it: within a step (ds <= 0.05, dp ~ ds^2 there); the
    # branch then runs back below the first target (at c1 = 0.3 it folds again there, out of reach of any target)
    assert_allclose(rep.folds[0], nu_fold, atol=2e-3)
    assert all(f < nu[0] for f in rep.folds[1:]), rep.folds
    np.testing.assert_array_equal(status, np.where(nu < nu_fold, st.OK, st.BRANCH_ENDED))
    assert np.all(np.isnan(line.arrays["power"][nu > nu_fold]))
    # below the fold the states are those of the quintic equation (not of the cubic one)
    below = nu < nu_fold
    assert np.all(line.arrays["residual"][below] > 1e-6)  # the cubic residual of a quintic state is not zero
    # and the same lattice with the cubic nonlinearity has no fold: every point is computed
    monkeypatch.undo()
    cubic = ws.solve_line(nu - chi, c1, 0.05, 0.04, -1, cells=cells, with_mode=False)
    assert np.all(cubic.arrays["status"] == st.OK) and not cubic.report.folds


class TwoCircles:
    """F = (|z - a|^2 - r_a^2)(|z - b|^2 - r_b^2), z = (x, p): circle A folds at p = r_a; circle B goes on to r_b."""

    bands = (0, 0)

    def __init__(self, xa: float = 2.0, ra: float = 1.0, xb: float = 5.0, rb: float = 1.5):
        self.xa, self.ra, self.xb, self.rb = xa, ra, xb, rb

    def _parts(self, x, p):
        return (x - self.xa) ** 2 + p**2 - self.ra**2, (x - self.xb) ** 2 + p**2 - self.rb**2

    def residual(self, x, p):
        a, b = self._parts(x, p)
        return a * b

    def jacobian(self, x, p):
        a, b = self._parts(x, p)
        return (2 * (x - self.xa) * b + 2 * (x - self.xb) * a).reshape(1, -1)

    def dfdp(self, x, p):
        a, b = self._parts(x, p)
        return 2 * p * (a + b)


# circle A from its left point (1, 0) upwards: x = 2 - sqrt(1 - p^2) up to the fold at p = 1, then back down.
# The target 1.0005 lies past the fold, but within one step of 0.99: the corrector there has no root on A near
# its predictor and goes on to circle B (x = 5 +- sqrt(2.25 - p^2)), which also reaches the target 1.1.
JUMP_TARGETS = [0.5, 0.99, 1.0005, 1.1]


def _run(problem, settings: Settings):
    cont = Continuation(problem, np.array([1.0]), 0.0, JUMP_TARGETS, settings)
    return {h.p: float(h.x[0]) for h in cont}, cont.report


@functools.cache
def _small_step_reference():
    """The same branch with steps 10 x shorter (ds_max = 5e-3), no guard: it follows A around its fold."""
    return _run(TwoCircles(), Settings(ds_max=5e-3, max_corrector_ratio=np.inf))


def _on_a(x, p):
    return abs((x - 2.0) ** 2 + p**2 - 1.0) < 1e-8


def _assert_jump_rejected(hits, rep, ref_hits, ref_rep):
    # the small-step continuation: A up to its fold at p = 1 (closed form), where it turns back for good
    assert list(ref_hits) == [0.5, 0.99] and all(_on_a(x, p) for p, x in ref_hits.items())
    assert "turned back" in ref_rep.reason and abs(ref_rep.folds[0] - 1.0) < 1e-5
    # the guarded run agrees with it: the step onto B was rejected, the fold passed, the branch ended there
    assert list(hits) == list(ref_hits)
    assert_allclose([hits[p] for p in hits], [ref_hits[p] for p in ref_hits], atol=1e-9)
    assert "turned back" in rep.reason and rep.rejected >= 1
    assert abs(rep.folds[0] - 1.0) < 2e-3


def test_the_jump_is_real_without_a_guard():
    """Without either guard the step past the fold lands on circle B: another branch, not A."""
    hits, rep = _run(TwoCircles(), Settings(max_corrector_ratio=np.inf))
    assert list(hits) == JUMP_TARGETS, (hits, rep.reason)
    for p in (1.0005, 1.1):  # past A's fold: on B
        assert not _on_a(hits[p], p) and abs((hits[p] - 5.0) ** 2 + p**2 - 2.25) < 1e-8


def test_the_corrector_distance_guard_rejects_a_jump_to_another_branch():
    problem = TwoCircles()
    hits, rep = _run(problem, Settings())  # the default: corrector distance <= 0.5 x the predictor distance
    _assert_jump_rejected(hits, rep, *_small_step_reference())


def test_the_power_guard_of_the_omega_lines_rejects_the_jump_on_its_own():
    """The omega lines' extra check (power within a factor 3 between steps), with the distance guard off."""
    from workers.states import continuation_settings

    problem = TwoCircles()
    settings = continuation_settings()
    settings.max_corrector_ratio = np.inf
    hits, rep = _run(problem, settings)
    _assert_jump_rejected(hits, rep, *_small_step_reference())


@pytest.mark.parametrize("method", ["phase-locked", "general"])
def test_a_point_whose_corrector_lands_on_the_trivial_state_is_not_converged(monkeypatch, method):
    """psi = 0 solves eq:stationary_system at every omega, so a corrector that lands there has converged, to a
    state that is no edge state: ``solve_line`` must record the point as ``not_converged`` (NaN variables, the
    reason in its state), never ``ok``. Produced by a continuation that, at one target, hands back what Newton
    finds from psi = 0 there (the trivial state, a true converged solution); the other points are untouched."""
    import workers.states as states_mod
    from workers.continuation import Hit
    from workers.newton import banded_solver, newton

    class LandsOnZeroAtTarget2(Continuation):
        def __iter__(self):
            for hit in super().__iter__():
                if hit.index == 2:
                    prob = self.problem
                    r = newton(functools.partial(prob.residual, p=hit.p), functools.partial(prob.jacobian, p=hit.p),
                               banded_solver(*prob.bands), np.zeros_like(hit.x))
                    assert r.converged and not r.x.any()
                    hit = Hit(hit.index, hit.p, r.x, r)
                yield hit

    omega = np.linspace(0.1, 0.4, 5)  # branch +1 at (h, Gamma) = (0.05, 0.04): onset at omega = chi = 0.03
    ref = states_mod.solve_line(omega, 0.5, 0.05, 0.04, 1, cells=12, method=method).arrays
    assert (ref["status"] == st.OK).all()
    monkeypatch.setattr(states_mod, "Continuation", LandsOnZeroAtTarget2)
    line = states_mod.solve_line(omega, 0.5, 0.05, 0.04, 1, cells=12, method=method, keep_states=True)
    a = line.arrays
    np.testing.assert_array_equal(a["status"], [st.OK, st.OK, st.NOT_CONVERGED, st.OK, st.OK])
    for name in ("power", "max_re_lambda", "localization", "edge_amplitude"):
        assert np.isnan(a[name][2]), name
        assert_allclose(np.delete(a[name], 2), np.delete(ref[name], 2), rtol=0, atol=0, err_msg=name)
    assert "trivial state" in line.states[2].message
