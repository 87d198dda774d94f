"""The verdict per grid point: stable, a real instability, or a finite-size instability, told apart by the lattice size.

A finite lattice discretizes the bulk bands; where a discrete bulk eigenvalue meets an edge internal mode of
opposite Krein signature a weak oscillatory instability appears that the semi-infinite lattice does not have.
Its growth rate falls as the lattice grows (about halving per doubling of the number of cells N), while the
growth rate of a true instability of the edge soliton converges (PHYSICS.md section 5). The localization of the
leading eigenmode does not tell them apart (it fails both ways), so a point that is unstable on the reference
lattice (``[lattice] cells``) is recomputed on larger lattices (``[verdict] factors`` times N; the state is the
same branch continued from the onset, ``workers.states.solve_line``, as on the reference lattice) and judged by
how its leading growth rate max Re lambda changes from lattice to lattice (:func:`classify`). The codes are the
atlas variable ``verdict`` (int8, CF ``flag_values`` / ``flag_meanings``, fill value 0 = not computed), mirroring
``workers.status``. :func:`stability_tolerance` is the one stability tolerance every reader uses.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from workers import status as st

__all__ = ["NOT_COMPUTED", "STABLE", "UNSTABLE", "FINITE_SIZE", "UNRESOLVED", "NO_STATE", "FLAGS", "FLAG_VALUES",
           "FLAG_MEANINGS", "NAMES", "STABILITY_TOL", "stability_tolerance", "Criterion", "DEFAULT_CRITERION",
           "VARIABLES", "VERDICT_SPECTRUM", "classify", "per_doubling_ratio", "judge_line", "lattice_scan"]

NOT_COMPUTED = 0  # fill value: the unit has not written this point
STABLE = 1  # max Re lambda <= tolerance on the reference lattice
UNSTABLE = 2  # an instability of the edge soliton: its growth rate converges as the lattice grows
FINITE_SIZE = 3  # unstable on the reference lattice, the growth rate falls toward zero as the lattice grows
UNRESOLVED = 4  # unstable on the reference lattice; the lattices tried do not settle it
NO_STATE = 5  # status is not ok: no state to judge

FLAGS = {"not_computed": NOT_COMPUTED, "stable": STABLE, "unstable": UNSTABLE, "finite_size": FINITE_SIZE,
         "unresolved": UNRESOLVED, "no_state": NO_STATE}
FLAG_VALUES = list(FLAGS.values())
FLAG_MEANINGS = " ".join(FLAGS)
NAMES = {v: k for k, v in FLAGS.items()}

# The stability tolerance on max Re lambda. The phase-locked path computes lambda = -Gamma + sqrt(Gamma^2 - sigma)
# from sigma in eig(B A); a round-off error d_sigma ~ eps ||B A|| ~ 1e-14 moves Re lambda near zero by about
# d_sigma / (2 max(Gamma, sqrt|sigma|)), which grows as Gamma -> 0 but never beyond sqrt(d_sigma) ~ 1e-7 (the
# conservative limit, where the Hamiltonian pairs +-sqrt(-sigma) sit on the imaginary axis); the general path's
# dense eig of L = S J_F has shown 9e-9 at h = Gamma (an exact neutral mode). One constant 1e-6 lies above all
# of these for every Gamma, and below the smallest rates the verdict has to judge (finite-size rates of 1e-4 at
# 200 cells), so it is not scaled with Gamma. docs/verdict.md has the argument; tests/test_verdict.py the bound.
STABILITY_TOL = 1e-6

# the phase-locked eigenvalue method on the larger lattices when the spec asks for "dense" (workers.stability)
VERDICT_SPECTRUM = "tridiagonal"

# the atlas variables this module adds: name -> dtype
VARIABLES = {"verdict": "int8", "max_re_lambda_large": "float64", "cells_large": "int32"}


def stability_tolerance(gamma=0.0):
    """The stability tolerance on max Re lambda at damping ``gamma`` (a float, or an array of gamma's shape).

    Stable means max Re lambda <= tolerance (PHYSICS.md section 5). It is the constant ``STABILITY_TOL`` for
    every Gamma >= 0 (the module comment says why); the function exists so that every reader asks one place.
    """
    g = np.asarray(gamma, dtype=float)
    if g.ndim == 0:
        return STABILITY_TOL
    return np.full(g.shape, STABILITY_TOL)


@dataclass(frozen=True)
class Criterion:
    """How an instability on the reference lattice is judged (the spec's ``[verdict]`` section).

    ``factors``: the larger lattices, as multiples of the reference number of cells, increasing.
    ``converged_rtol``: a rate that changes by at most this fraction from one lattice to the next has converged:
    ``unstable``, and no larger lattice is computed. ``finite_size_ratio``: a ratio per doubling (of the last two
    lattices, :func:`per_doubling_ratio`) at or below it is ``finite_size``. ``unstable_ratio``: a ratio per
    doubling in ``[unstable_ratio, 1 / unstable_ratio]`` is ``unstable``, unless the rate fell by more than
    ``finite_size_ratio`` per doubling from the reference lattice to the last one. Anything else is
    ``unresolved``.
    """

    factors: tuple[int, ...] = (2, 4)
    finite_size_ratio: float = 0.75
    unstable_ratio: float = 0.9
    converged_rtol: float = 1e-3

    def lattices(self, cells: int) -> list[int]:
        return [int(cells)] + [int(cells) * int(f) for f in self.factors]


DEFAULT_CRITERION = Criterion()


def per_doubling_ratio(rate_a: float, rate_b: float, cells_a: int, cells_b: int) -> float:
    """(rate_b / rate_a) ** (1 / log2(cells_b / cells_a)): the change of the rate per doubling of the lattice."""
    return float((rate_b / rate_a) ** (1.0 / math.log2(cells_b / cells_a)))


def _early(rates: list[float], tol: float, crit: Criterion) -> int | None:
    """The verdict if the rates so far already settle it (or no larger lattice can help), else None."""
    r0 = rates[0]
    if not math.isfinite(r0):
        return NO_STATE
    if r0 <= tol:
        return STABLE
    for k in range(1, len(rates)):
        r = rates[k]
        if not math.isfinite(r):
            return UNRESOLVED  # the state was not found on that lattice
        if r <= tol:
            return FINITE_SIZE  # the instability is gone on a larger lattice
        if abs(r / rates[k - 1] - 1.0) <= crit.converged_rtol:
            return UNSTABLE
    return None


def classify(rates, cells, tol: float = STABILITY_TOL, criterion: Criterion = DEFAULT_CRITERION) -> int:
    """The verdict from the leading growth rates ``rates[k]`` on the lattices of ``cells[k]`` unit cells.

    ``rates[0]`` is on the reference lattice, then the larger lattices in increasing order, as far as they were
    computed (NaN where the state was not found). See :class:`Criterion` and docs/verdict.md.
    """
    rates = [float(r) for r in rates]
    early = _early(rates, tol, criterion)
    if early is not None:
        return early
    if len(rates) < 2:
        return UNRESOLVED
    k = len(rates) - 1
    q = per_doubling_ratio(rates[-2], rates[-1], cells[k - 1], cells[k])
    q_total = per_doubling_ratio(rates[0], rates[-1], cells[0], cells[k])
    if q <= criterion.finite_size_ratio:
        return FINITE_SIZE
    # converged over the last doubling, and not after a fall (a rate that fell by more than finite_size_ratio per
    # doubling overall and then stalls is not settled; one that grew and then converged is: the reference
    # lattice underestimated a real rate)
    if criterion.unstable_ratio <= q <= 1.0 / criterion.unstable_ratio and q_total > criterion.finite_size_ratio:
        return UNSTABLE
    return UNRESOLVED


def _rates_on(omega: np.ndarray, c1: float, h: float, gamma: float, branch: int, cells: int, kw: dict) -> np.ndarray:
    from workers.states import solve_line

    if omega.size == 0:
        return np.empty(0)
    if kw.get("spectrum", "dense") == "dense":
        # the larger lattices' cost: the O(M^2) path, max Re lambda certified to 1e-10 against the dense one
        # (far below converged_rtol and the tolerance), dense where it cannot certify (docs/verdict.md, Cost)
        kw = {**kw, "spectrum": VERDICT_SPECTRUM}
    line = solve_line(omega, c1, h, gamma, branch, cells=cells, with_mode=False, **kw)
    rate = np.asarray(line.arrays["max_re_lambda"], dtype=float).copy()
    rate[line.arrays["status"] != st.OK] = np.nan
    return rate


def judge_line(arrays: dict[str, np.ndarray], omega, c1: float, h: float, gamma: float, branch: int, *,
               cells: int = 50, criterion: Criterion = DEFAULT_CRITERION, **kw) -> dict[str, np.ndarray]:
    """Fill ``verdict``, ``max_re_lambda_large`` and ``cells_large`` of one omega line (``solve_line``'s arrays).

    Only the points unstable on the reference lattice are recomputed, on each larger lattice in turn, and only
    until the rates settle them. ``kw``: the remaining ``solve_line`` settings (c2, boundary, method, tol,
    max_iter). Returns ``arrays`` (changed in place).
    """
    omega = np.asarray(omega, dtype=float)
    n = omega.size
    status = arrays["status"]
    ref = arrays["max_re_lambda"]
    tol = stability_tolerance(gamma)
    verdict = np.full(n, NO_STATE, dtype=np.int8)
    large = np.full(n, np.nan)
    cells_large = np.zeros(n, dtype=np.int32)
    ok = status == st.OK
    verdict[ok & (ref <= tol)] = STABLE
    todo = np.flatnonzero(ok & (ref > tol))
    lattices = criterion.lattices(cells)
    rates = {int(i): [float(ref[i])] for i in todo}
    for n_cells in lattices[1:]:
        pending = [i for i in todo if _early(rates[int(i)], tol, criterion) is None]
        if not pending:
            break
        pending = np.asarray(pending)
        got = _rates_on(omega[pending], c1, h, gamma, branch, n_cells, kw)
        for i, r in zip(pending, got):
            rates[int(i)].append(float(r))
            if math.isfinite(r):
                large[i] = r
                cells_large[i] = n_cells
    for i in todo:
        verdict[i] = classify(rates[int(i)], lattices, tol, criterion)
    arrays["verdict"] = verdict
    arrays["max_re_lambda_large"] = large
    arrays["cells_large"] = cells_large
    return arrays


def lattice_scan(omega: float, c1: float, h: float, gamma: float, branch: int, max_re_lambda: float, *,
                 cells: int = 50, criterion: Criterion = DEFAULT_CRITERION, **kw) -> tuple[int, list[dict]]:
    """The verdict of one point and the leading growth rate on each lattice it used, for ``sweep point``.

    ``max_re_lambda``: the rate on the reference lattice (NaN where there is no state). Returns
    ``(verdict, [{"cells": N, "max_re_lambda": rate}, ...])``, the reference lattice first.
    """
    tol = stability_tolerance(gamma)
    lattices = criterion.lattices(cells)
    rates = [float(max_re_lambda)]
    used = [{"cells": int(cells), "max_re_lambda": float(max_re_lambda)}]
    if math.isfinite(max_re_lambda) and max_re_lambda > tol:
        for n_cells in lattices[1:]:
            if _early(rates, tol, criterion) is not None:
                break
            r = float(_rates_on(np.array([float(omega)]), c1, h, gamma, branch, n_cells, kw)[0])
            rates.append(r)
            used.append({"cells": n_cells, "max_re_lambda": r})
    return classify(rates, lattices, tol, criterion), used
