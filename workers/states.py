"""Edge states along one omega line, continued from the onset, with their spectra.

``solve_line`` is what a work unit runs for one (c1, h, Gamma, branch): one continuation from the
onset serves the whole omega line. ``solve_point`` is the same for a single omega, keeping the state,
the spectrum and the leading eigenmode (for ``sweep point``, the plots and the dynamics).

Where the leading eigenmode lives is told by two fractions of its norm: ``mode_localization`` (first
quarter of the sites, the left edge) and ``mode_localization_right`` (last quarter, the right edge);
:func:`mode_region` names it ``left_edge``, ``right_edge`` or ``bulk``. On the open chain the right end carries
its own linear edge mode (lambda = -Gamma +- sqrt(h^2 - omega^2), parametrically unstable for |omega| < chi),
which the second fraction tells from a bulk mode (docs/open_chain.md).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from workers import closed_forms as cf
from workers import status as st
from workers.continuation import Continuation, ContinuationReport, Settings
from workers.lattice import Lattice, general_residual, make_lattice, phase_locked_residual
from workers.newton import banded_solver, newton
from workers.open_chain import HYBRIDIZATION_FACTOR, follow_left_edge
from workers.problems import GeneralProblem, PhaseLockedProblem
from workers.stability import SPECTRUM_METHODS, Spectrum, Tracker, general_spectrum, phase_locked_spectrum

__all__ = ["METHODS", "VARIABLES", "EdgeState", "LineResult", "solve_line", "solve_point", "START_NU", "ONSET_NU",
           "audit_mask", "line_seed",
           "OPEN_ENTRY_FACTOR", "EDGE_FRACTION", "open_edges_separated", "mode_localization_right", "mode_region",
           "continuation_settings"]

METHODS = ("phase-locked", "general")
START_NU = 2e-3  # where the branch is started from the onset profile (PHYSICS.md section 7)
ONSET_NU = 1e-12  # nu_s <= ONSET_NU * c2 is the onset itself, to round-off of omega - s chi: only psi = 0 there
OPEN_ENTRY_FACTOR = 4.0  # the open chain's left-edge state is entered at this * delta (or
# START_NU, the larger) when the line starts higher up the branch
EDGE_FRACTION = 0.5  # a mode with more than this fraction of its norm in an end quarter is an edge mode there

# atlas variables computed per point: name -> dtype
VARIABLES = {
    "max_re_lambda": "float64",
    "leading_imag": "float64",
    "power": "float64",
    "power_paper": "float64",
    "edge_amplitude": "float64",
    "localization": "float64",
    "mode_localization": "float64",
    "mode_localization_right": "float64",
    "newton_iterations": "int32",
    "residual": "float64",
    "status": "int8",
    "spectrum_audit": "float64",  # |max Re lambda (spectrum method) - max Re lambda (dense)| at audited points
    # the verdict and the growth rate on the largest lattice it used (workers.verdict; filled by workers.unit)
    "verdict": "int8",
    "max_re_lambda_large": "float64",
    "cells_large": "int32",
}


def audit_mask(n: int, fraction: float, seed: int) -> np.ndarray:
    """Which of ``n`` points are recomputed with the dense spectrum: a reproducible random ``fraction``."""
    if fraction <= 0:
        return np.zeros(n, dtype=bool)
    return np.random.default_rng(seed).random(n) < fraction


def line_seed(c1: float, h: float, gamma: float, branch: int) -> int:
    """A seed fixed by the omega line (so a re-run audits the same points), independent of the process.

    By |h|: the lines at h and -h audit the same points (the sign of h is not physics, PHYSICS.md section 3;
    a campaign may compute the line at -h as its mirror at +h, :meth:`sweep.plan.Plan.mirror`)."""
    import zlib

    return zlib.crc32(np.array([c1, abs(h), gamma, branch], dtype=float).tobytes())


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

    @property
    def mode_localization_right(self) -> float:
        return mode_localization_right(self.spectrum, self.lattice)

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


def open_edges_separated(c1: float, c2: float, cells: int) -> bool:
    """True if the open chain's left-edge state can be entered inside the gap: OPEN_ENTRY_FACTOR delta < c2 - c1.

    On a shorter chain (c1 = 0.95 at 20 cells, 0.9 at 10, 0.97 at 50) the left-edge state would separate from the
    two-edge states only inside the band, where no state is an edge state: the whole line is edge_modes_hybridized.
    """
    return OPEN_ENTRY_FACTOR * cf.open_edge_splitting(c1, c2, cells) < c2 - c1


def mode_localization_right(spec: Spectrum | None, lat: Lattice) -> float:
    """Fraction of the leading eigenmode's norm on the last quarter of the sites (the right edge).

    The mirror image of ``Spectrum.mode_localization`` (first quarter); NaN without a mode.
    """
    if spec is None or spec.mode is None:
        return float("nan")
    w = np.sum(np.abs(np.asarray(spec.mode)) ** 2, axis=0)
    tot = float(w.sum())
    return float(w[-lat.quarter:].sum() / tot) if tot > 0 else float("nan")


def mode_region(left, right, fraction: float = EDGE_FRACTION):
    """Where the leading mode lives: ``"left_edge"``, ``"right_edge"`` or ``"bulk"`` (numpy string array).

    ``left`` and ``right`` are ``mode_localization`` and ``mode_localization_right``: more than ``fraction`` of
    the norm in the first (last) quarter makes a left (right) edge mode; otherwise the mode is spread over the
    bulk of the lattice. NaN (no mode) gives ``""``. A diagnostic of the mode's shape, not a verdict on the
    instability (PHYSICS.md section 5: only the lattice size tells a finite-size instability).
    """
    left, right = np.asarray(left, dtype=float), np.asarray(right, dtype=float)
    out = np.where(left > fraction, "left_edge", np.where(right > fraction, "right_edge", "bulk"))
    out = np.where(np.isnan(left) | np.isnan(right), "", out)
    return out[()] if out.ndim == 0 else out


@dataclass
class LineResult:
    arrays: dict[str, np.ndarray]
    report: ContinuationReport | None = None
    states: list[EdgeState] = field(default_factory=list)


def _accept(x_old: np.ndarray, x_new: np.ndarray) -> bool:
    """A continuation step is a jump to another state if the power changes by more than a factor 3."""
    p_old, p_new = float(np.dot(x_old, x_old)), float(np.dot(x_new, x_new))
    if not np.isfinite(p_new) or p_new < 0.1 * min(p_old, 1.0):
        return False
    return p_new <= 3.0 * p_old + 1e-12 and p_new >= p_old / 3.0


def continuation_settings(tol: float = 1e-10, max_iter: int = 30) -> Settings:
    """The continuation settings of every omega line (also used by the boundary tracing, to meet the same states)."""
    return Settings(tol=tol, max_iter=max_iter, accept=_accept)


def _empty_arrays(n: int) -> dict[str, np.ndarray]:
    out = {}
    for name, dtype in VARIABLES.items():
        if dtype.startswith("float"):
            out[name] = np.full(n, np.nan)
        else:
            out[name] = np.zeros(n, dtype=dtype)
    return out


def _newton_start(problem, x0: np.ndarray, p0: float, settings: Settings, min_power: float) -> np.ndarray:
    """The start profile corrected by Newton at the start parameter, unless that falls onto the trivial state.

    The onset profile is exact only as nu -> 0; at nu = START_NU and c1 near c2 it is off by a few per cent, and a
    continuation started from it rejects every step as a jump (the corrector moves far from the predictor).
    """
    r = newton(lambda y: problem.residual(y, p0), lambda y: problem.jacobian(y, p0), banded_solver(*problem.bands),
               x0, tol=settings.tol, max_iter=settings.max_iter)
    if r.converged and np.all(np.isfinite(r.x)) and float(np.dot(r.x, r.x)) >= 0.5 * min_power:
        return r.x
    return x0


def solve_line(omega, c1: float, h: float, gamma: float, branch: int, *, cells: int = 50, c2: float = 1.0,
               boundary: str = "paper", method: str = "phase-locked", tol: float = 1e-10, max_iter: int = 30,
               keep_states: bool = False, with_mode: bool = True, spectrum: str = "dense",
               audit_fraction: float = 0.0) -> LineResult:
    """All atlas variables along an omega line at fixed (c1, h, Gamma, branch), as numpy arrays.

    Every point gets a status; a point that cannot be computed is data, never an exception. A point with
    nu_s <= ``ONSET_NU`` c2 is the onset itself (an omega grid point at s chi gives nu_s ~ 1e-17 by round-off):
    only the trivial state exists there, so it is ``below_onset`` on both branches. A converged state whose power
    is far below the onset slope times nu_s is the trivial state and never ``ok``. On the open chain, points with
    nu_s <= ``HYBRIDIZATION_FACTOR`` delta (``workers.open_chain``) are ``edge_modes_hybridized``, and the others
    get the left-edge state, reached from the paper-boundary state (``workers.open_chain.follow_left_edge``).
    ``spectrum`` is the phase-locked eigenvalue method (``workers.stability.SPECTRUM_METHODS``);
    ``audit_fraction`` of the computed points (a random choice seeded by the line) are recomputed with the
    dense method and get ``spectrum_audit`` = |difference of max Re lambda| (NaN elsewhere).
    """
    omega = np.asarray(omega, dtype=float)
    n = omega.size
    arrays = _empty_arrays(n)
    status = arrays["status"]
    if method not in METHODS:
        raise ValueError(f"`method` must be one of {METHODS} (got {method!r}).")
    if branch not in (1, -1):
        raise ValueError(f"`branch` must be 1 or -1 (got {branch!r}).")
    if spectrum not in SPECTRUM_METHODS:
        raise ValueError(f"`spectrum` must be one of {SPECTRUM_METHODS} (got {spectrum!r}).")
    lat = make_lattice(cells, c1, c2, boundary)
    if not c1 < c2:
        status[:] = st.NOT_TOPOLOGICAL
        return LineResult(arrays)
    if abs(h) < gamma:
        status[:] = st.NO_PHASE_LOCKED
        return LineResult(arrays)
    chi = cf.chi(h, gamma)
    nu = omega - branch * chi
    above = nu > ONSET_NU * c2
    status[~above] = st.BELOW_ONSET
    if boundary == "open":
        delta = cf.open_edge_splitting(c1, c2, cells)
        hybridized = above & (nu <= HYBRIDIZATION_FACTOR * delta)
        if not open_edges_separated(c1, c2, cells):
            hybridized = above.copy()
        status[hybridized] = st.EDGE_MODES_HYBRIDIZED
        above &= ~hybridized
    order = np.flatnonzero(above)
    order = order[np.argsort(nu[order], kind="stable")]
    if order.size == 0:
        return LineResult(arrays)
    # repeated omega values are computed once; increasing omega is increasing nu
    uniq_omega, inverse = np.unique(omega[order], return_inverse=True)
    uniq = uniq_omega - branch * chi
    nu_start = min(START_NU, float(uniq[0]))
    # the branch is started on the paper boundary (one edge); the open chain takes its left-edge state from there
    paper = lat if boundary == "paper" else make_lattice(cells, c1, c2, "paper")
    phi0 = cf.onset_profile(nu_start, paper.sites, c1, c2)
    slope = cf.onset_slope(c1, c2)

    settings = continuation_settings(tol, max_iter)
    z = cf.zeta(h, gamma, branch) if not (h == 0 and gamma == 0) else 1.0 + 0j
    if method == "phase-locked":
        problem, open_problem = PhaseLockedProblem(paper), PhaseLockedProblem(lat)
        x_start, p_start, targets = phi0, nu_start, uniq
    else:
        problem, open_problem = GeneralProblem(paper, gamma, h), GeneralProblem(lat, gamma, h)
        psi0 = z * phi0
        x_start = np.empty(2 * paper.sites)
        x_start[0::2], x_start[1::2] = psi0.real, psi0.imag
        p_start = nu_start + branch * chi
        targets = uniq_omega  # the omega grid itself, so that both paths solve at the same omega
    x_start = _newton_start(problem, x_start, p_start, settings, slope * nu_start)
    if boundary == "paper":
        cont = Continuation(problem, x_start, p_start, targets, settings)
        results = {hit.index: (hit.x, hit.newton) for hit in cont}
        rep = cont.report
    else:
        # enter the open chain low on the branch, where the padded paper state is close to the left-edge state
        # (deep in the band it is not), yet above the pitchfork at 2 delta where that state appears: at
        # OPEN_ENTRY_FACTOR delta, or START_NU if larger
        nu_entry = max(OPEN_ENTRY_FACTOR * delta, START_NU)
        p_entry = nu_entry if method == "phase-locked" else nu_entry + branch * chi
        extra = p_entry < float(targets[0])
        walk = np.concatenate([[p_entry], targets]) if extra else targets
        cont = Continuation(problem, x_start, p_start, walk, settings)
        found, rep = follow_left_edge(cont, open_problem, 1 if method == "phase-locked" else 2, walk, settings)
        results = {k - 1: v for k, v in found.items() if k > 0} if extra else found
    folded = bool(rep.folds) and "turned back" in rep.reason
    states: list[EdgeState] = []
    tracker = Tracker()
    audited = audit_mask(n, audit_fraction, line_seed(c1, h, gamma, branch))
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
        else:
            psi = x[0::2] + 1j * x[1::2]
        p = float(np.sum(np.abs(psi) ** 2))
        if not p >= 1e-3 * slope * float(uniq[u]):
            status[idx] = st.NOT_CONVERGED  # fell onto the trivial state: never a result
            if keep_states:
                states.append(EdgeState(st.NOT_CONVERGED, w, c1, h, gamma, branch, lat, method,
                                        message=f"Newton fell onto the trivial state (P = {p:.3g})"))
            continue
        if method == "phase-locked":
            spec = phase_locked_spectrum(x, lat, float(uniq[u]), chi, gamma, branch, with_mode=with_mode,
                                         method=spectrum, tracker=tracker)
            if audited[idx]:
                ref = phase_locked_spectrum(x, lat, float(uniq[u]), chi, gamma, branch, with_mode=False)
                arrays["spectrum_audit"][idx] = abs(ref.leading.real - spec.leading.real)
            resid_full = general_residual(np.ravel(np.column_stack([psi.real, psi.imag])), lat, w, gamma, h)
            residual = max(float(np.max(np.abs(phase_locked_residual(x, lat, float(uniq[u]))))),
                           float(np.max(np.abs(resid_full))))
        else:
            spec = general_spectrum(x, lat, w, gamma, h, with_mode=with_mode)
            residual = float(np.max(np.abs(general_residual(x, lat, w, gamma, h))))
        wts = np.abs(psi) ** 2
        status[idx] = st.OK
        arrays["power"][idx] = p
        arrays["power_paper"][idx] = cf.paper_power(float(uniq[u]), c1, c2)
        arrays["max_re_lambda"][idx] = spec.leading.real
        arrays["leading_imag"][idx] = abs(spec.leading.imag)
        arrays["edge_amplitude"][idx] = abs(psi[0])
        arrays["localization"][idx] = float(wts[: lat.quarter].sum() / wts.sum())
        arrays["mode_localization"][idx] = spec.mode_localization
        arrays["mode_localization_right"][idx] = mode_localization_right(spec, lat)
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
                     message=line.report.reason if line.report else _status_message(status, omega, lat, h, gamma,
                                                                                     branch))


def _status_message(status: int, omega: float, lat: Lattice, h: float, gamma: float, branch: int) -> str:
    """Why a point has no state, in one line (for ``sweep point``)."""
    if status == st.BELOW_ONSET:
        nu = float(cf.nu_of_omega(omega, h, gamma, branch))
        return (f"nu_s = {nu:.3g} is at or below the onset (nu_s <= {ONSET_NU:g} c2 counts as the onset): "
                "only the trivial state exists")
    if status == st.EDGE_MODES_HYBRIDIZED:
        nu = float(cf.nu_of_omega(omega, h, gamma, branch))
        delta = cf.open_edge_splitting(lat.c1, lat.c2, lat.cells)
        if not open_edges_separated(lat.c1, lat.c2, lat.cells):
            return (f"the two edge modes of this open chain hybridize at every nu: {OPEN_ENTRY_FACTOR:g} delta = "
                    f"{OPEN_ENTRY_FACTOR * delta:.3g} >= c2 - c1 (splitting delta = {delta:.3g}); no separate "
                    "left-edge state")
        return (f"nu_s = {nu:.3g} <= {HYBRIDIZATION_FACTOR:g} delta = {HYBRIDIZATION_FACTOR * delta:.3g}: the two edge "
                f"modes of the open chain hybridize (splitting delta = {delta:.3g}); no separate left-edge state")
    if status == st.NOT_TOPOLOGICAL:
        return "c1 >= c2: no topological edge mode at the left end"
    if status == st.NO_PHASE_LOCKED:
        return "|h| < Gamma: no phase-locked stationary state"
    return ""
