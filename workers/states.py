"""Edge states along one omega line, continued from the onset, with their spectra.

``solve_line`` is what a work unit runs for one (c1, h, Gamma, branch): one continuation from the
onset serves the whole omega line. ``solve_point`` is the same for a single omega, keeping the state,
the spectrum and the leading eigenmode (for ``sweep point``, the plots and the dynamics).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from workers import closed_forms as cf
from workers import status as st
from workers.continuation import Continuation, ContinuationReport, Settings
from workers.lattice import Lattice, general_residual, make_lattice, phase_locked_residual
from workers.problems import GeneralProblem, PhaseLockedProblem
from workers.stability import Spectrum, general_spectrum, phase_locked_spectrum

__all__ = ["METHODS", "VARIABLES", "EdgeState", "LineResult", "solve_line", "solve_point", "START_NU"]

METHODS = ("phase-locked", "general")
START_NU = 2e-3  # where the branch is started from the onset profile (PHYSICS.md section 7)

# atlas variables computed per point: name -> dtype
VARIABLES = {
    "max_re_lambda": "float64",
    "leading_imag": "float64",
    "power": "float64",
    "power_paper": "float64",
    "edge_amplitude": "float64",
    "localization": "float64",
    "mode_localization": "float64",
    "newton_iterations": "int32",
    "residual": "float64",
    "status": "int8",
    # the verdict and the growth rate on the largest lattice it used (workers.verdict; filled by workers.unit)
    "verdict": "int8",
    "max_re_lambda_large": "float64",
    "cells_large": "int32",
}


@dataclass
class EdgeState:
    """One stationary edge state and its linear spectrum."""

    status: int
    omega: float
    c1: float
    h: float
    gamma: float
    branch: int
    lattice: Lattice
    method: str
    psi: np.ndarray | None = None  # complex, M sites
    spectrum: Spectrum | None = None
    newton_iterations: int = 0
    residual: float = float("nan")
    message: str = ""

    @property
    def nu(self) -> float:
        return float(cf.nu_of_omega(self.omega, self.h, self.gamma, self.branch))

    @property
    def power(self) -> float:
        return float(np.sum(np.abs(self.psi) ** 2)) if self.psi is not None else float("nan")

    @property
    def localization(self) -> float:
        if self.psi is None:
            return float("nan")
        w = np.abs(self.psi) ** 2
        return float(w[: self.lattice.quarter].sum() / w.sum())

    def mode_psi(self) -> np.ndarray | None:
        """The leading eigenmode as a complex perturbation of psi (unit norm, real part of the mode)."""
        if self.spectrum is None or self.spectrum.mode is None:
            return None
        x, y = self.spectrum.mode
        # an oscillatory mode is complex: the real perturbation is its real part
        if self.method == "phase-locked":
            d = cf.zeta(self.h, self.gamma, self.branch) * (np.real(x) + 1j * np.real(y))
            du, dv = d.real, d.imag
        else:
            du, dv = np.real(x), np.real(y)
        d = du + 1j * dv
        n = np.linalg.norm(d)
        return d / n if n > 0 else d


@dataclass
class LineResult:
    arrays: dict[str, np.ndarray]
    report: ContinuationReport | None = None
    states: list[EdgeState] = field(default_factory=list)


def _empty_arrays(n: int) -> dict[str, np.ndarray]:
    out = {}
    for name, dtype in VARIABLES.items():
        if dtype.startswith("float"):
            out[name] = np.full(n, np.nan)
        else:
            out[name] = np.zeros(n, dtype=dtype)
    return out


def solve_line(omega, c1: float, h: float, gamma: float, branch: int, *, cells: int = 50, c2: float = 1.0,
               boundary: str = "paper", method: str = "phase-locked", tol: float = 1e-10, max_iter: int = 30,
               keep_states: bool = False, with_mode: bool = True) -> LineResult:
    """All atlas variables along an omega line at fixed (c1, h, Gamma, branch), as numpy arrays.

    Every point gets a status; a point that cannot be computed is data, never an exception.
    """
    omega = np.asarray(omega, dtype=float)
    n = omega.size
    arrays = _empty_arrays(n)
    status = arrays["status"]
    if method not in METHODS:
        raise ValueError(f"`method` must be one of {METHODS} (got {method!r}).")
    if branch not in (1, -1):
        raise ValueError(f"`branch` must be 1 or -1 (got {branch!r}).")
    lat = make_lattice(cells, c1, c2, boundary)
    if not c1 < c2:
        status[:] = st.NOT_TOPOLOGICAL
        return LineResult(arrays)
    if abs(h) < gamma:
        status[:] = st.NO_PHASE_LOCKED
        return LineResult(arrays)
    chi = cf.chi(h, gamma)
    nu = omega - branch * chi
    above = nu > 0
    status[~above] = st.BELOW_ONSET
    arrays["power_paper"][:] = cf.paper_power(nu, c1, c2)
    arrays["power_paper"][~above] = np.nan
    order = np.flatnonzero(above)
    order = order[np.argsort(nu[order], kind="stable")]
    if order.size == 0:
        return LineResult(arrays)
    # repeated omega values are computed once; increasing omega is increasing nu
    uniq_omega, inverse = np.unique(omega[order], return_inverse=True)
    uniq = uniq_omega - branch * chi
    nu_start = min(START_NU, float(uniq[0]))
    phi0 = cf.onset_profile(nu_start, lat.sites, c1, c2)
    slope = cf.onset_slope(c1, c2)

    def power_of(x):
        return float(np.dot(x, x))

    def accept(x_old, x_new):
        p_old, p_new = power_of(x_old), power_of(x_new)
        if not np.isfinite(p_new) or p_new < 0.1 * min(p_old, 1.0):
            return False
        return p_new <= 3.0 * p_old + 1e-12 and p_new >= p_old / 3.0

    settings = Settings(tol=tol, max_iter=max_iter, accept=accept)
    z = cf.zeta(h, gamma, branch) if not (h == 0 and gamma == 0) else 1.0 + 0j
    if method == "phase-locked":
        problem = PhaseLockedProblem(lat)
        x_start, p_start, targets = phi0, nu_start, uniq
    else:
        problem = GeneralProblem(lat, gamma, h)
        psi0 = z * phi0
        x_start = np.empty(2 * lat.sites)
        x_start[0::2], x_start[1::2] = psi0.real, psi0.imag
        p_start = nu_start + branch * chi
        targets = uniq_omega  # the omega grid itself, so that both paths solve at the same omega
    cont = Continuation(problem, x_start, p_start, targets, settings)
    results: dict[int, tuple] = {}
    for hit in cont:
        results[hit.index] = (hit.x, hit.newton)
    rep = cont.report
    folded = bool(rep.folds) and "turned back" in rep.reason
    states: list[EdgeState] = []
    for k, idx in enumerate(order):
        u = inverse[k]
        w = float(omega[idx])
        if u not in results:
            status[idx] = st.BRANCH_ENDED if folded else st.NOT_CONVERGED
            if keep_states:
                states.append(EdgeState(int(status[idx]), w, c1, h, gamma, branch, lat, method, message=rep.reason))
            continue
        x, nres = results[u]
        if method == "phase-locked":
            psi = z * x
            spec = phase_locked_spectrum(x, lat, float(uniq[u]), chi, gamma, branch, with_mode=with_mode)
            resid_full = general_residual(np.ravel(np.column_stack([psi.real, psi.imag])), lat, w, gamma, h)
            residual = max(float(np.max(np.abs(phase_locked_residual(x, lat, float(uniq[u]))))),
                           float(np.max(np.abs(resid_full))))
        else:
            psi = x[0::2] + 1j * x[1::2]
            spec = general_spectrum(x, lat, w, gamma, h, with_mode=with_mode)
            residual = float(np.max(np.abs(general_residual(x, lat, w, gamma, h))))
        p = float(np.sum(np.abs(psi) ** 2))
        if p < 0.1 * slope * float(uniq[u]) * 1e-2:
            status[idx] = st.NOT_CONVERGED  # fell onto the trivial state
            continue
        wts = np.abs(psi) ** 2
        status[idx] = st.OK
        arrays["power"][idx] = p
        arrays["max_re_lambda"][idx] = spec.leading.real
        arrays["leading_imag"][idx] = abs(spec.leading.imag)
        arrays["edge_amplitude"][idx] = abs(psi[0])
        arrays["localization"][idx] = float(wts[: lat.quarter].sum() / wts.sum())
        arrays["mode_localization"][idx] = spec.mode_localization
        arrays["newton_iterations"][idx] = nres.iterations
        arrays["residual"][idx] = residual
        if keep_states:
            states.append(EdgeState(st.OK, w, c1, h, gamma, branch, lat, method, psi, spec, nres.iterations,
                                    residual, "converged"))
    return LineResult(arrays, rep, states)


def solve_point(omega: float, c1: float, h: float, gamma: float, branch: int, **kw) -> EdgeState:
    """One state at ``omega``, continued from the onset, with its spectrum and leading eigenmode."""
    lat = make_lattice(kw.get("cells", 50), c1, kw.get("c2", 1.0), kw.get("boundary", "paper"))
    method = kw.get("method", "phase-locked")
    line = solve_line([omega], c1, h, gamma, branch, keep_states=True, **kw)
    if line.states:
        return line.states[0]
    status = int(line.arrays["status"][0])
    return EdgeState(status, float(omega), c1, h, gamma, branch, lat, method,
                     message=line.report.reason if line.report else "")
