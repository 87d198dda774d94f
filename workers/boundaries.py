"""Stability and existence boundaries of one (branch, Gamma, h) panel, traced to Newton tolerance.

By the exact phase-locked reduction (PHYSICS.md section 2) the state at (omega, c1) is the conservative real
state phi at nu_s = omega - s chi, so every boundary of a panel is a curve in (nu, c1) on which a function of
that real state vanishes:

* a **stability boundary**: max Re lambda = 0, lambda = -Gamma + sqrt(Gamma^2 - sigma), sigma in eig(B A)
  (the reduced spectrum of ``workers.stability.phase_locked_spectrum``, the atlas's own). Its **type** is that
  of the eigenvalue crossing there: exponential (a real sigma through 0, Im lambda = 0) or oscillatory (a
  complex sigma crossing the parabola Re sigma = (Im sigma)^2 / (4 Gamma^2), with Im lambda != 0);
* an **existence boundary** where it is not a closed form: a fold of the branch in nu (the continuation from
  the onset turns back there), solved as the Moore-Spence system G(phi) = 0, J v = 0, l . v = 1.

Method (the why is in docs/boundaries.md). The panel's grid classes (from the atlas) mark every grid edge
whose two ends differ; on each such edge the crossing is solved on the segment itself: the state by Newton
from the grid state at the nearer end (the grid states are the atlas's, met again by the same continuation
from the onset), max Re lambda by the reduced spectrum, the root by Brent's method on max Re lambda where it
changes sign (Gamma > 0: there lambda is a smooth function of the parameters, max Re lambda piecewise
smooth), by bisection of the class otherwise (Gamma = 0: Re lambda grows like the square root of the
distance past a Krein collision, so only bracketing is reliable). The crossings are joined into curves by
the marching-squares topology of the grid cells (a saddle cell is decided by the class at its centre), then
each chord is refined by a crossing solved on its perpendicular bisector. No eigenvalue is followed by
index: max Re lambda is continuous, so the corners where the leading eigenvalue changes are found as they
are. Codim-2 points: a type change is located by repeated bisection of the chord between two points of
different type, down to ``CODIM2_TOL`` grid cells; where a curve crosses the band edge nu = |c2 - c1| the
crossing is solved on the band-edge line; a curve that ends inside the grid meets another boundary (a
region without a state, or another class).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import brentq

from workers import closed_forms as cf
from workers.continuation import Continuation
from workers.lattice import Lattice, make_lattice, phase_locked_jacobian_banded, phase_locked_residual
from workers.newton import banded_solver, newton
from workers.problems import PhaseLockedProblem
from workers.stability import phase_locked_spectrum
from workers.states import START_NU, _accept, continuation_settings

__all__ = ["CLASS_NONE", "CLASS_STABLE", "CLASS_UNSTABLE", "CLASS_FINITE_SIZE", "CLASS_ENDED", "CLASS_OTHER",
           "KINDS", "TYPES", "FLAGS", "ENDS", "IMAG_TOL", "CODIM2_TOL", "Panel", "BoundaryPoint", "Curve",
           "PanelResult", "PanelSolver", "trace_panel", "crossing_on_segment", "suspect_points", "SUSPECT_MARGIN"]

# grid classes (the input; the sweep side derives them from the atlas's verdict or status)
CLASS_NONE = 0  # no state by a closed form (below onset, not topological, ...) or not computed
CLASS_STABLE = 1
CLASS_UNSTABLE = 2  # an edge instability
CLASS_FINITE_SIZE = 3  # an instability that vanishes as the lattice grows (the verdict's finite_size)
CLASS_ENDED = 4  # no state because the continuation ended (a fold, or no convergence): an existence boundary
CLASS_OTHER = 5  # a state whose class is traced by no boundary here (the verdict's unresolved)

# curve kinds, point types, point flags, curve ends (int8 codes in the stored table)
KINDS = {"stability": 1, "finite_size": 2, "existence": 3}
TYPES = {"exponential": 1, "oscillatory": 2, "fold": 3}
FLAGS = {"grid_edge": 1, "refined": 2, "type_change": 3, "band_edge": 4}
ENDS = {"closed": 0, "grid_boundary": 1, "meets_boundary": 2}
IMAG_TOL = 1e-6  # |Im lambda| below this at the crossing: exponential
SUSPECT_MARGIN = 0.25  # a stable local maximum of max Re lambda above -SUSPECT_MARGIN * Gamma is a suspect
CODIM2_TOL = 1e-7  # a type change is bisected down to this many grid cells along the curve

# which class pairs each kind of boundary separates
_PAIRS = {"stability": (CLASS_STABLE, CLASS_UNSTABLE), "finite_size": (CLASS_STABLE, CLASS_FINITE_SIZE)}
_OK = (CLASS_STABLE, CLASS_UNSTABLE, CLASS_FINITE_SIZE, CLASS_OTHER)


@dataclass
class Panel:
    """One (branch, Gamma, h) panel of an atlas: its grid, the class of every point, and the lattice."""

    omega: np.ndarray
    c1: np.ndarray
    classes: np.ndarray  # (n_c1, n_omega) int, CLASS_*
    h: float
    gamma: float
    branch: int
    cells: int = 50
    c2: float = 1.0
    boundary: str = "paper"
    tol: float = 1e-10  # Newton tolerance (the atlas's solver.tol)
    max_iter: int = 30
    unstable_tol: float = 1e-8  # max Re lambda above this: unstable (the class of a recomputed point)
    max_re: np.ndarray | None = None  # (n_c1, n_omega) max Re lambda of the grid, for :func:`suspect_points`


@dataclass
class BoundaryPoint:
    omega: float
    c1: float
    nu: float
    imag: float  # |Im lambda| of the crossing eigenvalue (NaN on a fold)
    type: int  # TYPES
    flag: int  # FLAGS
    phi: np.ndarray | None = field(default=None, repr=False)
    residual: float = float("nan")  # max Re lambda at the point (stability) or max |G| (fold)


@dataclass
class Curve:
    kind: int
    points: list[BoundaryPoint]
    closed: bool
    ends: tuple[int, int]  # ENDS at the first and the last point
    seed: tuple[int, int, int, int]  # the grid edge it was started from: (c1 index, omega index, c1 index, omega index)


@dataclass
class PanelResult:
    curves: list[Curve]
    evaluations: int
    unresolved_edges: int  # grid edges whose recomputed ends did not bracket a crossing (or a fold not found)
    seconds: float = 0.0
    suspects: int = -1  # stable grid points where a tongue may pass unseen (:func:`suspect_points`); -1: not judged


@dataclass
class _Eval:
    phi: np.ndarray | None
    leading: complex = complex("nan")

    @property
    def max_re(self) -> float:
        return float(self.leading.real)


class PanelSolver:
    """States, spectra and crossings of one panel. Deterministic: every state comes from a fixed seed."""

    def __init__(self, panel: Panel):
        self.p = panel
        self.chi = cf.chi(panel.h, panel.gamma)
        self.conservative = panel.gamma == 0.0 and panel.h == 0.0
        self.domega = float(np.median(np.diff(panel.omega))) if panel.omega.size > 1 else 1.0
        self.dc1 = float(np.median(np.diff(panel.c1))) if panel.c1.size > 1 else 1.0
        self._lattices: dict[float, Lattice] = {}
        self._rows: dict[int, dict[int, np.ndarray]] = {}
        self.evaluations = 0
        self.solve = banded_solver(1, 1)

    # ---- lattice, states
    def lattice(self, c1: float) -> Lattice:
        lat = self._lattices.get(c1)
        if lat is None:
            lat = self._lattices[c1] = make_lattice(self.p.cells, c1, self.p.c2, self.p.boundary)
        return lat

    def nu(self, omega: float) -> float:
        return float(omega - self.p.branch * self.chi)

    def row(self, i: int) -> dict[int, np.ndarray]:
        """The grid states of row c1[i] (omega index -> phi), by the atlas's continuation from the onset."""
        if i in self._rows:
            return self._rows[i]
        p = self.p
        c1 = float(p.c1[i])
        lat = self.lattice(c1)
        ok = np.flatnonzero(np.isin(p.classes[i], _OK))
        nu = np.array([self.nu(w) for w in p.omega])
        ok = ok[nu[ok] > 0]
        out: dict[int, np.ndarray] = {}
        if ok.size:
            order = ok[np.argsort(nu[ok], kind="stable")]
            targets, inverse = np.unique(nu[order], return_inverse=True)
            nu_start = min(START_NU, float(targets[0]))
            phi0 = cf.onset_profile(nu_start, lat.sites, c1, p.c2)
            cont = Continuation(PhaseLockedProblem(lat), phi0, nu_start, targets,
                                continuation_settings(p.tol, p.max_iter))
            hits = {hit.index: hit.x for hit in cont}
            for k, j in enumerate(order):
                if inverse[k] in hits:
                    out[int(j)] = hits[inverse[k]]
        self._rows[i] = out
        return out

    def grid_state(self, i: int, j: int) -> np.ndarray | None:
        return self.row(i).get(j)

    def _newton(self, phi0: np.ndarray, nu: float, c1: float):
        lat = self.lattice(c1)
        r = newton(lambda x: phase_locked_residual(x, lat, nu), lambda x: phase_locked_jacobian_banded(x, lat, nu),
                   self.solve, phi0, tol=self.p.tol, max_iter=self.p.max_iter)
        if r.converged and _accept(phi0, r.x) and float(r.x @ r.x) > 1e-12:
            return r.x
        return None

    def state_at(self, omega: float, c1: float, seed: tuple[float, float, np.ndarray]) -> np.ndarray | None:
        """The state at (omega, c1) by Newton from ``seed`` = (omega0, c1_0, phi0); marching in steps if needed."""
        w0, c0, phi0 = seed
        nu, nu0 = self.nu(omega), self.nu(w0)
        if nu <= 0:
            return None
        for steps in (1, 4, 16):
            x = phi0
            for k in range(1, steps + 1):
                a = k / steps
                x = self._newton(x, nu0 + a * (nu - nu0), c0 + a * (c1 - c0))
                if x is None:
                    break
            if x is not None:
                return x
        return None

    def evaluate(self, omega: float, c1: float, seed) -> _Eval:
        phi = self.state_at(omega, c1, seed)
        if phi is None:
            return _Eval(None)
        self.evaluations += 1
        p = self.p
        spec = phase_locked_spectrum(phi, self.lattice(c1), self.nu(omega), self.chi, p.gamma, p.branch,
                                     with_mode=False)
        return _Eval(phi, complex(spec.leading))

    def unstable(self, e: _Eval) -> bool:
        return e.max_re > self.p.unstable_tol

    # ---- crossings
    def crossing(self, a: tuple[float, float], b: tuple[float, float], seed_a, seed_b,
                 flag: int) -> BoundaryPoint | None:
        """The point on the segment a -> b where max Re lambda crosses zero (see :func:`crossing_on_segment`)."""
        (wa, ca), (wb, cb) = a, b

        def at(t: float) -> _Eval:
            return self.evaluate(wa + t * (wb - wa), ca + t * (cb - ca), seed_a if t <= 0.5 else seed_b)

        ea, eb = at(0.0), at(1.0)
        if ea.phi is None or eb.phi is None or self.unstable(ea) == self.unstable(eb):
            return None
        cache: dict[float, _Eval] = {0.0: ea, 1.0: eb}

        def f(t: float) -> float:
            e = cache.get(t)
            if e is None:
                e = cache[t] = at(t)
            return e.max_re if e.phi is not None else float("nan")

        fa, fb = ea.max_re, eb.max_re
        t_root = None
        if not self.conservative and fa * fb < 0:
            try:
                t_root = brentq(f, 0.0, 1.0, xtol=1e-14, rtol=1e-15, maxiter=200)
            except (ValueError, RuntimeError):
                t_root = None
        if t_root is None:  # bisection of the class (Gamma = 0, or no sign change of max Re lambda itself)
            lo, hi = 0.0, 1.0
            unstable_lo = self.unstable(ea)
            for _ in range(60):
                mid = 0.5 * (lo + hi)
                e = cache[mid] = at(mid)
                if e.phi is None:
                    return None
                if self.unstable(e) == unstable_lo:
                    lo = mid
                else:
                    hi = mid
                if hi - lo < 1e-10:  # of the segment (at most a grid step): below 1e-12 in omega on the paper's grid
                    break
            t_root = hi if not unstable_lo else lo  # the unstable end: its leading eigenvalue is the crossing one
        e = cache.get(t_root) or at(t_root)
        if e.phi is None:
            return None
        imag = abs(e.leading.imag)
        w, c = wa + t_root * (wb - wa), ca + t_root * (cb - ca)
        kind = TYPES["oscillatory"] if imag > IMAG_TOL else TYPES["exponential"]
        return BoundaryPoint(w, c, self.nu(w), imag, kind, flag, e.phi, e.max_re)

    def fold(self, a: tuple[float, float], b: tuple[float, float], seed: tuple[float, float, np.ndarray],
             flag: int) -> BoundaryPoint | None:
        """The fold of the branch on the segment a -> b (in (omega, c1)): Moore-Spence, from ``seed``'s state."""
        (wa, ca), (wb, cb) = a, b
        w0, c0, phi0 = seed
        dnu, dc1 = self.nu(wb) - self.nu(wa), cb - ca
        m = phi0.size
        t = 0.0 if abs(w0 - wa) + abs(c0 - ca) <= abs(w0 - wb) + abs(c0 - cb) else 1.0
        lat0 = self.lattice(c0)
        jac0 = lat0.k_dense() + np.diag(3 * phi0**2 - self.nu(w0))
        vals, vecs = np.linalg.eigh(jac0)
        v = vecs[:, int(np.argmin(np.abs(vals)))].copy()
        ell = v.copy()
        phi = phi0.copy()
        kprime = None
        for _ in range(40):
            nu, c1 = self.nu(wa) + t * dnu, ca + t * dc1
            lat = make_lattice(self.p.cells, c1, self.p.c2, self.p.boundary)
            if kprime is None:
                kprime = np.diag(np.where(np.arange(m - 1) % 2 == 0, 1.0, 0.0), 1)
                kprime = kprime + kprime.T
            jac = lat.k_dense() + np.diag(3 * phi**2 - nu)
            g = phase_locked_residual(phi, lat, nu)
            jv = jac @ v
            res = np.concatenate([g, jv, [ell @ v - 1.0]])
            if float(np.max(np.abs(res))) < self.p.tol:
                break
            big = np.zeros((2 * m + 1, 2 * m + 1))
            big[:m, :m] = jac
            big[:m, 2 * m] = -phi * dnu + kprime @ phi * dc1
            big[m:2 * m, :m] = np.diag(6 * phi * v)
            big[m:2 * m, m:2 * m] = jac
            big[m:2 * m, 2 * m] = -v * dnu + kprime @ v * dc1
            big[2 * m, m:2 * m] = ell
            try:
                step = np.linalg.solve(big, -res)
            except np.linalg.LinAlgError:
                return None
            phi, v, t = phi + step[:m], v + step[m:2 * m], t + step[2 * m]
            if not np.all(np.isfinite(phi)) or abs(t) > 10:
                return None
        else:
            return None
        if not (-1e-9 <= t <= 1 + 1e-9) or not _accept(phi0, phi):
            return None
        w, c = wa + t * (wb - wa), ca + t * dc1
        return BoundaryPoint(w, c, self.nu(w), float("nan"), TYPES["fold"], flag, phi,
                             float(np.max(np.abs(res[:m]))))

    # ---- helpers in grid units
    def scaled(self, pt: BoundaryPoint) -> np.ndarray:
        return np.array([pt.omega / self.domega, pt.c1 / self.dc1])

    def unscale(self, x: np.ndarray) -> tuple[float, float]:
        return float(x[0] * self.domega), float(x[1] * self.dc1)


def crossing_on_segment(panel: Panel, a: tuple[float, float], b: tuple[float, float],
                        seed: tuple[float, float, np.ndarray]) -> BoundaryPoint | None:
    """max Re lambda = 0 on the straight segment a -> b of (omega, c1), states by Newton from ``seed``.

    Returns None if the two ends have the same class (no bracket). Used by the queries along one c1 or omega.
    """
    solver = PanelSolver(panel)
    return solver.crossing(a, b, seed, seed, FLAGS["grid_edge"])


# --------------------------------------------------------------------------- marching squares
def _edges_of_cell(i: int, j: int):
    """The four edges of cell (i, j) in order bottom, right, top, left; an edge is (i0, j0, i1, j1), sorted."""
    return [(i, j, i, j + 1), (i, j + 1, i + 1, j + 1), (i + 1, j, i + 1, j + 1), (i, j, i + 1, j)]


def _cell_links(classes: np.ndarray, pair: tuple[int, int], crossing_edges: set, centre_class) -> dict:
    """For every cell, the pairs of crossing edges it connects (marching squares)."""
    n_c, n_w = classes.shape
    links: dict[tuple, list] = {}
    cells = sorted({(min(e[0], e[2]) - d_i, min(e[1], e[3]) - d_j) for e in crossing_edges
                    for d_i, d_j in ((0, 0), (1, 0), (0, 1))})
    for i, j in cells:
        if not (0 <= i < n_c - 1 and 0 <= j < n_w - 1):
            continue
        edges = [e for e in _edges_of_cell(i, j) if e in crossing_edges]
        if len(edges) == 2:
            links.setdefault(edges[0], []).append(edges[1])
            links.setdefault(edges[1], []).append(edges[0])
        elif len(edges) == 4:
            bl = classes[i, j]
            c = centre_class(i, j)
            b, r, t, le = _edges_of_cell(i, j)
            # centre like the bottom-left corner: the other two corners are cut off
            pairs = [(b, r), (t, le)] if c == bl else [(b, le), (r, t)]
            for e1, e2 in pairs:
                links.setdefault(e1, []).append(e2)
                links.setdefault(e2, []).append(e1)
    return links


def _chains(nodes: list, links: dict) -> list[tuple[list, bool]]:
    """Walk the link graph into chains (open ones from their ends first, then the closed ones)."""
    seen: set = set()
    out = []
    degree = {n: len(set(links.get(n, []))) for n in nodes}
    for start in [n for n in nodes if degree[n] <= 1] + [n for n in nodes if degree[n] > 1]:
        if start in seen:
            continue
        chain = [start]
        seen.add(start)
        prev, cur = None, start
        closed = False
        while True:
            nxt = [n for n in links.get(cur, []) if n != prev and n in degree]
            nxt = [n for n in nxt if n not in seen] or ([start] if start in nxt and len(chain) > 2 else [])
            if not nxt:
                break
            if nxt[0] == start:
                closed = True
                break
            prev, cur = cur, nxt[0]
            chain.append(cur)
            seen.add(cur)
        out.append((chain, closed))
    return out


def trace_panel(panel: Panel, *, finite_size: bool = False, existence: bool = True, refine: int = 1) -> PanelResult:
    """Every boundary of one panel: stability (edge instabilities), finite-size on request, existence (folds)."""
    import time

    t0 = time.perf_counter()
    solver = PanelSolver(panel)
    curves: list[Curve] = []
    unresolved = 0
    kinds = ["stability"] + (["finite_size"] if finite_size else []) + (["existence"] if existence else [])
    for kind in kinds:
        found, missed = _trace_kind(solver, kind, refine)
        curves += found
        unresolved += missed
    suspects = -1 if panel.max_re is None or panel.gamma <= 0 else len(suspect_points(panel))
    return PanelResult(curves, solver.evaluations, unresolved, time.perf_counter() - t0, suspects)


def suspect_points(panel: Panel, margin: float = SUSPECT_MARGIN) -> list[tuple[int, int]]:
    """Stable grid points past which an unstable tongue narrower than a grid cell may pass unseen (Gamma > 0).

    A tongue that enters and leaves between two neighbouring grid points of the same class changes nothing at
    the grid points: max Re lambda has the same sign at both ends (that is what the same class means), so no
    sign change at the ends can seed it, and no grid-edge seeding is complete. What the grid does show is the
    approach: a stable point where max Re lambda (continuous for Gamma > 0) has a strict local maximum along its
    row or column, above -``margin`` Gamma (the damped plateau is -Gamma), is a place where the growth rate
    rises toward zero and falls again between grid points. These points are counted (``suspects`` of the
    panel), not traced. For Gamma = 0 every stable point has max Re lambda = 0 (a Hamiltonian spectrum), so
    the grid carries no such sign: returns [] (docs/boundaries.md, "What it does not see").
    """
    if panel.max_re is None or panel.gamma <= 0:
        return []
    m = np.asarray(panel.max_re, dtype=float)
    stable = np.asarray(panel.classes) == CLASS_STABLE
    out = set()
    for axis in (0, 1):
        a = np.moveaxis(m, axis, 1)  # neighbours along the last axis
        s = np.moveaxis(stable, axis, 1)
        with np.errstate(invalid="ignore"):
            peak = (a[:, 1:-1] > a[:, :-2]) & (a[:, 1:-1] > a[:, 2:]) & (a[:, 1:-1] > -margin * panel.gamma)
        peak &= s[:, 1:-1] & np.isfinite(a[:, :-2]) & np.isfinite(a[:, 2:])
        for r, c in zip(*np.nonzero(peak)):
            out.add((int(r), int(c) + 1) if axis == 1 else (int(c) + 1, int(r)))
    return sorted(out)


def _trace_kind(solver: PanelSolver, kind: str, refine: int) -> tuple[list[Curve], int]:
    """The curves of one kind of boundary in the panel, and the number of grid edges that gave no point."""
    panel = solver.p
    cls = np.asarray(panel.classes)
    n_c, n_w = cls.shape
    existence = kind == "existence"
    pair = (0, 0) if existence else _PAIRS[kind]

    def is_cross(c_a, c_b) -> bool:
        if existence:
            return (c_a in _OK and c_b == CLASS_ENDED) or (c_b in _OK and c_a == CLASS_ENDED)
        return {int(c_a), int(c_b)} == set(pair)

    edges = []
    for i in range(n_c):
        for j in range(n_w):
            if j + 1 < n_w and is_cross(cls[i, j], cls[i, j + 1]):
                edges.append((i, j, i, j + 1))
            if i + 1 < n_c and is_cross(cls[i, j], cls[i + 1, j]):
                edges.append((i, j, i + 1, j))
    points: dict[tuple, BoundaryPoint] = {}
    unresolved = 0
    for e in edges:
        i0, j0, i1, j1 = e
        a = (float(panel.omega[j0]), float(panel.c1[i0]))
        b = (float(panel.omega[j1]), float(panel.c1[i1]))
        pt = None
        if existence:
            ok_end = (i0, j0) if cls[i0, j0] in _OK else (i1, j1)
            phi = solver.grid_state(*ok_end)
            if phi is not None:
                seed = (float(panel.omega[ok_end[1]]), float(panel.c1[ok_end[0]]), phi)
                pt = solver.fold(a, b, seed, FLAGS["grid_edge"])
        else:
            pa, pb = solver.grid_state(i0, j0), solver.grid_state(i1, j1)
            if pa is not None and pb is not None:
                pt = solver.crossing(a, b, (*a, pa), (*b, pb), FLAGS["grid_edge"])
        if pt is None:
            unresolved += 1
        else:
            points[e] = pt

    def centre_class(i: int, j: int):
        phi = solver.grid_state(i, j)
        if phi is None:
            return cls[i, j]
        w = 0.5 * (panel.omega[j] + panel.omega[j + 1])
        c = 0.5 * (panel.c1[i] + panel.c1[i + 1])
        if existence:
            return cls[i, j] if solver.state_at(w, c, (panel.omega[j], panel.c1[i], phi)) is not None else -1
        e = solver.evaluate(w, c, (float(panel.omega[j]), float(panel.c1[i]), phi))
        if e.phi is None:
            return -1
        return pair[1] if solver.unstable(e) else pair[0]

    curves = []
    links = _cell_links(cls, pair, set(points), centre_class)
    for chain, closed in _chains(sorted(points), links):
        pts = [points[e] for e in chain]
        ends = (ENDS["closed"], ENDS["closed"]) if closed else tuple(
            ENDS["grid_boundary"] if _on_grid_boundary(e, n_c, n_w) else ENDS["meets_boundary"]
            for e in (chain[0], chain[-1]))
        if not existence:
            pts = _refine(solver, pts, closed, refine)
            pts = _type_changes(solver, pts)
            pts = _band_edge(solver, pts)
        curves.append(Curve(KINDS[kind], pts, closed, ends, chain[0]))
    return curves, unresolved


def _on_grid_boundary(e: tuple, n_c: int, n_w: int) -> bool:
    i0, j0, i1, j1 = e
    if i0 == i1:  # along omega: a boundary edge if its row is the first or the last
        return i0 in (0, n_c - 1)
    return j0 in (0, n_w - 1)


def _bisector_crossing(solver: PanelSolver, a: BoundaryPoint, b: BoundaryPoint, flag: int,
                       half: float = 0.5) -> BoundaryPoint | None:
    """A crossing on the perpendicular bisector of the chord a-b (in grid units), half-length ``half`` x chord."""
    xa, xb = solver.scaled(a), solver.scaled(b)
    d = xb - xa
    length = float(np.hypot(*d))
    if length == 0:
        return None
    n = np.array([-d[1], d[0]]) / length
    mid = 0.5 * (xa + xb)
    p0, p1 = solver.unscale(mid - half * length * n), solver.unscale(mid + half * length * n)
    seed = (a.omega, a.c1, a.phi)
    return solver.crossing(p0, p1, seed, (b.omega, b.c1, b.phi), flag) if a.phi is not None else None


def _refine(solver: PanelSolver, pts: list[BoundaryPoint], closed: bool, levels: int) -> list[BoundaryPoint]:
    for _ in range(levels):
        out = []
        pairs = list(zip(pts, pts[1:] + ([pts[0]] if closed else [])))
        for a, b in pairs:
            out.append(a)
            if float(np.hypot(*(solver.scaled(b) - solver.scaled(a)))) < 0.25:
                continue
            x = _bisector_crossing(solver, a, b, FLAGS["refined"])
            if x is not None:
                out.append(x)
        if not closed:
            out.append(pts[-1])
        pts = out
    return pts


def _type_changes(solver: PanelSolver, pts: list[BoundaryPoint]) -> list[BoundaryPoint]:
    """Bisect every chord whose ends differ in type down to CODIM2_TOL grid cells; mark the codim-2 point."""
    out = [pts[0]] if pts else []
    for a, b in zip(pts, pts[1:]):
        if a.type != b.type:
            left, right, inner = a, b, []
            for _ in range(40):
                if float(np.hypot(*(solver.scaled(right) - solver.scaled(left)))) < CODIM2_TOL:
                    break
                x = _bisector_crossing(solver, left, right, FLAGS["refined"])
                if x is None:
                    break
                inner.append(x)
                if x.type == left.type:
                    left = x
                else:
                    right = x
            inner.sort(key=lambda p: float(np.hypot(*(solver.scaled(p) - solver.scaled(a)))))
            # the codim-2 point: the last of the pair that brackets the change, flagged
            k = inner.index(left) if left in inner else -1
            if k >= 0:
                inner[k] = BoundaryPoint(left.omega, left.c1, left.nu, left.imag, left.type, FLAGS["type_change"],
                                         left.phi, left.residual)
            elif inner:
                r = inner.index(right)
                inner[r] = BoundaryPoint(right.omega, right.c1, right.nu, right.imag, right.type,
                                         FLAGS["type_change"], right.phi, right.residual)
            out.extend(inner)
        out.append(b)
    return out


def _band_edge(solver: PanelSolver, pts: list[BoundaryPoint]) -> list[BoundaryPoint]:
    """Where a chord crosses the band edge nu = c2 - c1, solve the crossing on the band-edge line itself."""
    c2 = solver.p.c2
    out = [pts[0]] if pts else []
    for a, b in zip(pts, pts[1:]):
        ea, eb = a.nu - (c2 - a.c1), b.nu - (c2 - b.c1)
        if ea * eb < 0 and a.phi is not None and b.phi is not None:
            s = ea / (ea - eb)
            c_mid = a.c1 + s * (b.c1 - a.c1)
            half = abs(b.c1 - a.c1) + abs(b.nu - a.nu)

            def band(c):
                return (float(c2 - c + solver.p.branch * solver.chi), float(c))

            x = solver.crossing(band(c_mid - half), band(c_mid + half), (a.omega, a.c1, a.phi),
                                (b.omega, b.c1, b.phi), FLAGS["band_edge"])
            if x is not None:
                out.append(x)
        out.append(b)
    return out
