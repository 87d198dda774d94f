"""Newton's method with banded Jacobians that reports failure as data.

``newton`` never raises because a point did not converge: it returns a ``NewtonResult`` with
``converged``, ``iterations``, ``residual`` (max norm) and a ``message``, as SciPy's
``integrate._ivp`` returns a result object. A sweep records a non-converged point as a status.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.linalg import LinAlgError, solve_banded

__all__ = ["NewtonResult", "newton", "banded_solver"]


@dataclass
class NewtonResult:
    x: np.ndarray
    converged: bool
    iterations: int
    residual: float
    message: str


def banded_solver(lower: int, upper: int) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
    """A linear solver for a Jacobian in LAPACK banded storage with the given bandwidths."""

    def solve(ab: np.ndarray, rhs: np.ndarray) -> np.ndarray:
        return solve_banded((lower, upper), ab, rhs, overwrite_ab=True, check_finite=False)

    return solve


def newton(
    residual: Callable[[np.ndarray], np.ndarray],
    jacobian: Callable[[np.ndarray], np.ndarray],
    solve: Callable[[np.ndarray, np.ndarray], np.ndarray],
    x0: np.ndarray,
    *,
    tol: float = 1e-10,
    max_iter: int = 30,
    max_step: float | None = None,
    polish: bool = True,
) -> NewtonResult:
    """Solve residual(x) = 0 from x0.

    Converged when the max norm of the residual is below ``tol``; with ``polish`` one more step is
    then taken (nearly free with a banded factorization, and it brings the state to round-off, so that
    two independent solver paths agree far below ``tol``). ``max_step`` bounds the max norm of one
    step (damped Newton).
    """
    x = np.array(x0, dtype=float, copy=True)
    f = residual(x)
    res = float(np.max(np.abs(f))) if f.size else 0.0
    if not np.isfinite(res):
        return NewtonResult(x, False, 0, res, "residual is not finite at the initial guess")
    if res < tol * 1e-2:
        return NewtonResult(x, True, 0, res, "initial guess is a root")
    for it in range(1, max_iter + 1):
        try:
            with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
                dx = solve(jacobian(x), -f)
        except (LinAlgError, ValueError) as exc:
            return NewtonResult(x, False, it, res, f"singular Jacobian ({exc})")
        step = float(np.max(np.abs(dx)))
        if not np.isfinite(step):
            return NewtonResult(x, False, it, res, "Newton step is not finite (singular Jacobian)")
        if max_step is not None and step > max_step:
            dx *= max_step / step
        x += dx
        f = residual(x)
        res = float(np.max(np.abs(f)))
        if not np.isfinite(res):
            return NewtonResult(x, False, it, res, "residual is not finite")
        if res < tol:
            if polish and step > 1e-13:
                try:
                    x2 = x + solve(jacobian(x), -f)
                    f2 = residual(x2)
                    res2 = float(np.max(np.abs(f2)))
                    if res2 <= res:
                        x, res = x2, res2
                except (LinAlgError, ValueError):
                    pass
            return NewtonResult(x, True, it, res, "converged")
    return NewtonResult(x, False, max_iter, res, f"no convergence in {max_iter} iterations")
