"""Continuation of a solution branch x(p) of F(x, p) = 0 to an increasing list of target values of p.

The code knows nothing of SSH lattices: it sees a :class:`Problem` (residual, banded Jacobian and its
bandwidths, derivative in the parameter), as pacopy does. ``Continuation`` is an iterator: each item
is a :class:`Hit`, the converged state exactly at the next target. Between targets it takes
pseudo-arclength steps (tangent predictor, bordered Newton corrector), so a fold is passed rather than
stepped over; targets are reached by a natural-parameter corrector at exactly the target value, so the
branch never steps over one. The step halves on failure and grows on success; a corrector that lands
far from its predictor counts as a failure (a jump to another state, PHYSICS.md section 7). When it
stops early, ``report`` says where and why.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
from scipy.linalg import LinAlgError, solve_banded

from workers.newton import NewtonResult, newton

__all__ = ["Problem", "Hit", "ContinuationReport", "Continuation"]


class Problem(Protocol):
    bands: tuple[int, int]

    def residual(self, x: np.ndarray, p: float) -> np.ndarray: ...

    def jacobian(self, x: np.ndarray, p: float) -> np.ndarray: ...

    def dfdp(self, x: np.ndarray, p: float) -> np.ndarray: ...


@dataclass
class Hit:
    index: int  # index of the target in the list
    p: float
    x: np.ndarray
    newton: NewtonResult


@dataclass
class ContinuationReport:
    reached: int = 0  # number of targets reached
    steps: int = 0  # accepted steps (arclength and landing)
    rejected: int = 0
    folds: list[float] = field(default_factory=list)  # parameter values where dp/ds changed sign
    stopped_at: float | None = None  # parameter value of the last accepted state
    reason: str = ""  # why it stopped ("all targets reached" when it did not stop early)
    newton_iterations: int = 0


@dataclass
class Settings:
    tol: float = 1e-10
    max_iter: int = 30
    ds_min: float = 1e-7
    ds_max: float = 0.05
    grow: float = 1.6
    max_steps: int = 20000
    max_corrector_ratio: float = 0.5  # corrector distance / predictor distance above which a step is a jump
    accept: Callable[[np.ndarray, np.ndarray], bool] | None = None  # extra check (old x, new x)


class Continuation:
    """Iterate over the targets reached by continuing (x_start, p_start) in increasing p."""

    def __init__(self, problem: Problem, x_start: np.ndarray, p_start: float, targets, settings: Settings | None = None,
                 ds0: float | None = None):
        self.problem = problem
        self.x = np.asarray(x_start, dtype=float)
        self.p = float(p_start)
        self.targets = np.asarray(targets, dtype=float)
        if self.targets.size and np.any(np.diff(self.targets) <= 0):
            raise ValueError("continuation targets must be strictly increasing")
        if self.targets.size and self.targets[0] < self.p - 1e-15:
            raise ValueError("the first target lies below the start of the branch")
        self.settings = settings or Settings()
        gaps = np.diff(np.concatenate([[self.p], self.targets]))
        default = float(np.median(gaps)) if gaps.size else 1e-2
        self.ds = min(ds0 if ds0 is not None else max(default, 1e-4), self.settings.ds_max)
        self.report = ContinuationReport()

    # -- linear algebra -------------------------------------------------------------
    def _solve(self, ab: np.ndarray, rhs: np.ndarray) -> np.ndarray:
        return solve_banded(self.problem.bands, ab, rhs, overwrite_ab=True, check_finite=False)

    def _tangent(self, x: np.ndarray, p: float, previous: np.ndarray | None) -> np.ndarray:
        """Unit tangent (dx/ds, dp/ds) from J b = F_p: t ~ (-b, 1), oriented along ``previous``."""
        b = self._solve(self.problem.jacobian(x, p), self.problem.dfdp(x, p))
        t = np.concatenate([-b, [1.0]])
        t /= np.linalg.norm(t)
        if previous is not None and float(t @ previous) < 0:
            t = -t
        if previous is None and t[-1] < 0:
            t = -t
        return t

    def _arclength_newton(self, x0: np.ndarray, p0: float, t: np.ndarray, ds: float):
        """Bordered Newton on F(x, p) = 0, t . ((x, p) - (x0, p0)) = ds, from the tangent predictor."""
        s = self.settings
        tx, tp = t[:-1], t[-1]
        x = x0 + ds * tx
        p = p0 + ds * tp
        res = np.inf
        for it in range(1, s.max_iter + 1):
            f = self.problem.residual(x, p)
            g = float(tx @ (x - x0) + tp * (p - p0) - ds)
            res = float(np.max(np.abs(f)))
            if res < s.tol and abs(g) < s.tol:
                return x, p, NewtonResult(x, True, it - 1, res, "converged")
            rhs = np.column_stack([f, self.problem.dfdp(x, p)])
            try:
                ab = self._solve(self.problem.jacobian(x, p), rhs)
            except (LinAlgError, ValueError):
                return x, p, NewtonResult(x, False, it, res, "singular Jacobian")
            a, b = ab[:, 0], ab[:, 1]
            den = tp - float(tx @ b)
            if den == 0 or not np.isfinite(den):
                return x, p, NewtonResult(x, False, it, res, "singular bordered system")
            dp = (-g + float(tx @ a)) / den
            x = x - a - b * dp
            p = p + dp
            if not np.all(np.isfinite(x)):
                return x, p, NewtonResult(x, False, it, res, "Newton step is not finite")
        return x, p, NewtonResult(x, False, s.max_iter, res, "no convergence")

    def _newton_at(self, p: float, x0: np.ndarray) -> NewtonResult:
        """Natural-parameter Newton at fixed p."""
        return newton(lambda y: self.problem.residual(y, p), lambda y: self.problem.jacobian(y, p), self._solve, x0,
                      tol=self.settings.tol, max_iter=self.settings.max_iter)

    def _acceptable(self, x_old: np.ndarray, x_pred: np.ndarray, x_new: np.ndarray) -> bool:
        s = self.settings
        predicted = float(np.max(np.abs(x_pred - x_old)))
        corrected = float(np.max(np.abs(x_new - x_pred)))
        if corrected > s.max_corrector_ratio * max(predicted, 1e-6):
            return False
        if s.accept is not None and not s.accept(x_old, x_new):
            return False
        return True

    # -- the iterator ---------------------------------------------------------------
    def __iter__(self) -> Iterator[Hit]:
        s = self.settings
        rep = self.report
        targets = self.targets
        i = 0
        # a first target at the start itself
        while i < targets.size and abs(targets[i] - self.p) <= 1e-14 * max(1.0, abs(self.p)):
            r = self._newton_at(self.p, self.x)
            rep.newton_iterations += r.iterations
            if not r.converged:
                rep.reason = f"no convergence at the start p={self.p:.6g}: {r.message}"
                rep.stopped_at = self.p
                return
            self.x = r.x
            rep.reached += 1
            yield Hit(i, self.p, r.x.copy(), r)
            i += 1
        try:
            t = self._tangent(self.x, self.p, None)
        except (LinAlgError, ValueError):
            rep.reason = f"singular Jacobian at the start p={self.p:.6g}"
            rep.stopped_at = self.p
            return
        backward_steps = 0
        p_max = self.p
        while i < targets.size:
            if rep.steps + rep.rejected >= s.max_steps:
                rep.reason = f"step limit ({s.max_steps}) reached at p={self.p:.6g}"
                break
            target = float(targets[i])
            tp = float(t[-1])
            if tp > 0 and self.p + self.ds * tp >= target - 1e-15:
                # land exactly on the target with a natural-parameter corrector
                pred = self.x + t[:-1] * (target - self.p) / tp
                r = self._newton_at(target, pred)
                rep.newton_iterations += r.iterations
                if r.converged and self._acceptable(self.x, pred, r.x):
                    try:
                        t_new = self._tangent(r.x, target, t)
                    except (LinAlgError, ValueError):
                        t_new = t
                    self.x, self.p, t = r.x, target, t_new
                    rep.steps += 1
                    rep.reached += 1
                    p_max = max(p_max, target)
                    yield Hit(i, target, r.x.copy(), r)
                    i += 1
                    self.ds = min(self.ds * s.grow, s.ds_max)
                    continue
                rep.rejected += 1
                self.ds = 0.5 * min(self.ds, (target - self.p) / tp)
            else:
                xn, pn, r = self._arclength_newton(self.x, self.p, t, self.ds)
                rep.newton_iterations += r.iterations
                pred = self.x + self.ds * t[:-1]
                if r.converged and self._acceptable(self.x, pred, xn):
                    try:
                        t_new = self._tangent(xn, pn, t)
                    except (LinAlgError, ValueError):
                        t_new = t
                    if np.sign(t_new[-1]) != np.sign(t[-1]) and t[-1] != 0:
                        rep.folds.append(float(pn))
                    self.x, self.p, t = xn, pn, t_new
                    rep.steps += 1
                    self.ds = min(self.ds * s.grow, s.ds_max)
                    if t[-1] <= 0:
                        backward_steps += 1
                        if self.p < targets[0] - 1.0 or backward_steps > 2000:
                            fold = rep.folds[-1] if rep.folds else p_max
                            rep.reason = f"the branch turned back at a fold near p={fold:.6g} and did not come forward"
                            break
                    continue
                rep.rejected += 1
                self.ds *= 0.5
            if self.ds < s.ds_min:
                fold = f" after a fold near p={rep.folds[-1]:.6g}" if rep.folds else ""
                rep.reason = (f"step size fell below {s.ds_min:g} at p={self.p:.6g}{fold}"
                              f" (next target {target:.6g}): no acceptable corrector")
                break
        else:
            rep.reason = "all targets reached"
        rep.stopped_at = self.p
