"""The one function a sweep task calls: compute a work unit -> arrays.

A unit is all of omega for a block of c1 values at one (branch, Gamma, h): exactly one zarr chunk
of every atlas variable. One continuation from the onset serves each omega line.
"""

from __future__ import annotations

import time

import numpy as np

from workers.states import VARIABLES, solve_line
from workers.verdict import DEFAULT_CRITERION, Criterion, judge_line

__all__ = ["compute_unit", "VARIABLES"]


def compute_unit(omega, c1_values, h: float, gamma: float, branch: int, *, cells: int = 50, c2: float = 1.0,
                 boundary: str = "paper", method: str = "phase-locked", tol: float = 1e-10,
                 max_iter: int = 30, spectrum: str = "dense", audit_fraction: float = 0.0,
                 verdict: Criterion | dict | None = None) -> dict[str, np.ndarray]:
    """Atlas variables of one unit, each an array of shape (len(c1_values), len(omega)).

    Also returns ``"compute_seconds"`` (a float: the unit's own compute time, for the overhead figures).
    Never raises because a point failed: every point carries a status (``workers.status``). The points unstable
    on the reference lattice of ``cells`` cells are recomputed on the larger lattices of ``verdict`` (a
    ``workers.verdict.Criterion`` or its fields as a dict; default ``DEFAULT_CRITERION``) for the ``verdict``.
    """
    t0 = time.perf_counter()
    omega = np.asarray(omega, dtype=float)
    c1_values = np.atleast_1d(np.asarray(c1_values, dtype=float))
    if verdict is None:
        criterion = DEFAULT_CRITERION
    elif isinstance(verdict, Criterion):
        criterion = verdict
    else:
        criterion = Criterion(**{k: (tuple(v) if k == "factors" else v) for k, v in dict(verdict).items()})
    out = {name: np.empty((c1_values.size, omega.size), dtype=dtype) for name, dtype in VARIABLES.items()}
    for i, c1 in enumerate(c1_values):
        line = solve_line(omega, float(c1), float(h), float(gamma), int(branch), cells=cells, c2=c2,
                          boundary=boundary, method=method, tol=tol, max_iter=max_iter, spectrum=spectrum,
                          audit_fraction=audit_fraction)
        judge_line(line.arrays, omega, float(c1), float(h), float(gamma), int(branch), cells=cells,
                   criterion=criterion, c2=c2, boundary=boundary, method=method, tol=tol, max_iter=max_iter,
                   spectrum=spectrum)
        for name in VARIABLES:
            out[name][i] = line.arrays[name]
    out["compute_seconds"] = time.perf_counter() - t0
    return out
