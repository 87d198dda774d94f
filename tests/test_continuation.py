"""Newton and continuation on problems with known answers (folds, no roots, exact landing)."""

import numpy as np
import pytest
from numpy.testing import assert_allclose, assert_array_equal

from workers.continuation import Continuation
from workers.newton import banded_solver, newton


class Cubic:
    """F(x, p) = x^3 - 3x - p: an S-shaped branch with folds at (x, p) = (-1, 2) and (1, -2)."""

    bands = (0, 0)

    def residual(self, x, p):
        return x**3 - 3 * x - p

    def jacobian(self, x, p):
        return (3 * x**2 - 3).reshape(1, -1)

    def dfdp(self, x, p):
        return -np.ones_like(x)


class Circle:
    """F(x, p) = x^2 + p^2 - 1 from (x, p) = (-1, 0): one fold at p = 1, then the branch turns back for good."""

    bands = (0, 0)

    def residual(self, x, p):
        return x**2 + p**2 - 1

    def jacobian(self, x, p):
        return (2 * x).reshape(1, -1)

    def dfdp(self, x, p):
        return 2 * p * np.ones_like(x)


def test_lands_exactly_on_every_target_and_passes_two_folds():
    targets = np.array([-10.0, -4.0, 0.0, 1.5, 1.99, 5.0, 7.0])
    cont = Continuation(Cubic(), np.array([-3.0]), -18.0, targets)
    hits = list(cont)
    assert [h.index for h in hits] == list(range(targets.size))
    for h in hits:
        assert h.p == targets[h.index]  # exactly, not nearly
        assert abs(Cubic().residual(h.x, h.p)[0]) < 1e-10
    lower = [h.x[0] for h in hits[:5]]
    assert all(x < -1 for x in lower)  # the lower sheet up to the fold at p = 2
    assert hits[5].x[0] > 2  # after two folds, the upper sheet
    assert_allclose(hits[5].x[0] ** 3 - 3 * hits[5].x[0], 5.0, atol=1e-10)
    assert len(cont.report.folds) == 2
    assert_allclose(sorted(cont.report.folds), [-2.0, 2.0], atol=0.05)
    assert cont.report.reason == "all targets reached"


def test_reports_where_and_why_it_stopped_at_a_fold():
    cont = Continuation(Circle(), np.array([-1.0]), 0.0, [0.5, 0.9, 1.2])
    hits = list(cont)
    assert [h.p for h in hits] == [0.5, 0.9]
    assert cont.report.reached == 2
    assert cont.report.folds and abs(cont.report.folds[0] - 1.0) < 0.05
    assert "fold" in cont.report.reason


def test_newton_reports_failure_instead_of_raising():
    r = newton(lambda x: x**2 + 1, lambda x: (2 * x).reshape(1, -1), banded_solver(0, 0), np.array([0.3]),
               max_iter=15)
    assert not r.converged and r.iterations == 15 and r.residual > 0.5
    r = newton(lambda x: x**2 + 1, lambda x: (2 * x).reshape(1, -1), banded_solver(0, 0), np.array([0.0]))
    assert not r.converged
    assert "singular" in r.message.lower() or "finite" in r.message.lower(), r.message


def test_newton_converges_quadratically():
    r = newton(lambda x: x**2 - 2, lambda x: (2 * x).reshape(1, -1), banded_solver(0, 0), np.array([1.0]))
    assert r.converged and r.iterations <= 6
    assert abs(r.x[0] - np.sqrt(2)) < 1e-15


@pytest.mark.parametrize("method", ["phase-locked", "general"])
def test_a_line_newton_cannot_follow_is_data_not_an_exception(method):
    """One Newton iteration allowed: the continuation cannot leave the onset, so every point above the onset
    is ``not_converged`` (with NaN variables) and those below it ``below_onset``; nothing raises."""
    from workers import status as st
    from workers.states import solve_line

    omega = np.linspace(-0.1, 0.5, 7)  # branch +1 at (h, Gamma) = (0.05, 0.04): onset at omega = chi = 0.03
    line = solve_line(omega, 0.5, 0.05, 0.04, 1, cells=12, method=method, max_iter=1)
    status = line.arrays["status"]
    assert_array_equal(status, np.where(omega > 0.03, st.NOT_CONVERGED, st.BELOW_ONSET))
    assert np.all(np.isnan(line.arrays["power"])) and np.all(np.isnan(line.arrays["max_re_lambda"]))
    assert "no acceptable corrector" in line.report.reason
    # and with the default Newton the same line is computed
    ok = solve_line(omega, 0.5, 0.05, 0.04, 1, cells=12, method=method).arrays["status"]
    assert_array_equal(ok, np.where(omega > 0.03, st.OK, st.BELOW_ONSET))
