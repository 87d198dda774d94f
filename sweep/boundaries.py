"""Traced boundaries of an atlas: the grid classes, the curve tables in the atlas's store, and the queries.

The numerics are :mod:`workers.boundaries`; the tracing runs as units of the campaign engine, one per
(branch, gamma, h) panel (:class:`sweep.plan.PanelUnit`, the task :func:`sweep.runner.run_boundary_unit`,
the driver :func:`sweep.runner.run_boundaries`). Layout in the store (docs/boundaries.md):

- ``boundary_panels/<ib>-<ig>-<ih>``: one group per traced panel, written by its task, committed by the
  attribute ``sweep_boundaries_options`` (the hash of the tracing options) set last. A rerun traces only the
  panels without that commit, so a killed tracing resumes and gives the same curves.
- ``boundaries``: all panels in one tidy table, written by the driver at the end:
  ``xarray.open_zarr(store, group="boundaries")``. Dimension ``point`` (one row per point on a curve:
  ``curve_index``, ``branch``, ``gamma``, ``h``, ``kind``, ``omega``, ``c1``, ``nu``, ``imag_lambda``, ``type``,
  ``flag``, ``residual``) and dimension ``curve`` (``curve_branch``, ``curve_gamma``, ``curve_h``,
  ``curve_kind``, ``closed``, ``start``, ``end``, ``n_points``, ``seed_omega``, ``seed_c1``). The int8 codes
  carry CF ``flag_values`` / ``flag_meanings``; ``ds[[...point variables...]].to_dataframe()`` is the table.

:func:`classes` is the one place that turns an atlas panel into grid classes: the ``verdict`` variable when
the atlas has one, else ``status == ok`` and ``max_re_lambda > UNSTABLE_TOL``.
"""

from __future__ import annotations

import hashlib
import json
from typing import Any

import numpy as np

from workers import boundaries as wb
from workers import status as st
from workers import verdict as vd

__all__ = ["UNSTABLE_TOL", "METHOD", "classes", "options_doc", "options_hash", "panel_problem", "panel_table",
           "combine", "trace_unit", "crossings", "summary_rows", "POINT_VARIABLES", "CURVE_VARIABLES"]

UNSTABLE_TOL = vd.STABILITY_TOL  # an atlas without a verdict: max Re lambda above the one tolerance is unstable
METHOD = ("crossings of max Re lambda = 0 solved on every grid edge whose ends differ (Brent on max Re lambda, "
          "bisection of the class when Gamma = 0), states by Newton from the atlas's grid states, joined by "
          "marching squares, refined on chord bisectors; folds by the Moore-Spence system")
POINT_VARIABLES = ("curve_index", "branch", "gamma", "h", "kind", "omega", "c1", "nu", "imag_lambda", "type", "flag",
                   "residual")
CURVE_VARIABLES = ("curve_branch", "curve_gamma", "curve_h", "curve_kind", "closed", "start", "end", "n_points",
                   "seed_omega", "seed_c1")
# the verdict (workers.verdict) -> the tracing's grid classes
_VERDICT_CLASS = {vd.STABLE: wb.CLASS_STABLE, vd.UNSTABLE: wb.CLASS_UNSTABLE, vd.FINITE_SIZE: wb.CLASS_FINITE_SIZE,
                  vd.UNRESOLVED: wb.CLASS_OTHER}


def _flags(codes: dict[str, int]) -> dict[str, Any]:
    return {"flag_values": list(codes.values()), "flag_meanings": " ".join(codes)}


def classes(sl) -> np.ndarray:
    """Grid classes (``workers.boundaries.CLASS_*``) of one panel slice with dims (c1, omega)."""
    status = np.asarray(sl.status.transpose("c1", "omega").values)
    ended = np.isin(status, (st.BRANCH_ENDED, st.NOT_CONVERGED))
    out = np.where(ended, wb.CLASS_ENDED, wb.CLASS_NONE).astype(np.int8)
    if "verdict" in sl:
        verdict = np.asarray(sl.verdict.transpose("c1", "omega").values)
        for v, c in _VERDICT_CLASS.items():
            out[verdict == v] = c
        return out
    ok = status == st.OK
    m = np.asarray(sl.max_re_lambda.transpose("c1", "omega").values, dtype=float)
    with np.errstate(invalid="ignore"):
        out[ok] = np.where(m[ok] > UNSTABLE_TOL, wb.CLASS_UNSTABLE, wb.CLASS_STABLE)
    return out


def options_doc(*, finite_size: bool = False, existence: bool = True, refine: int = 1) -> dict[str, Any]:
    return {"finite_size": bool(finite_size), "existence": bool(existence), "refine": int(refine),
            "unstable_tol": UNSTABLE_TOL, "version": 2}


def options_hash(options: dict[str, Any]) -> str:
    return hashlib.sha256(json.dumps(options, sort_keys=True).encode()).hexdigest()[:16]


def _lattice(attrs: dict) -> dict[str, Any]:
    return {"cells": int(attrs.get("lattice_cells", 50)), "c2": float(attrs.get("lattice_c2", 1.0)),
            "boundary": str(attrs.get("lattice_boundary", "paper")), "tol": float(attrs.get("solver_tol", 1e-10)),
            "max_iter": int(attrs.get("solver_max_iter", 30))}


def panel_problem(sl, attrs: dict) -> wb.Panel:
    """The numerics' view of one panel slice (dims c1, omega) of an atlas with root attributes ``attrs``."""
    max_re = (np.asarray(sl.max_re_lambda.transpose("c1", "omega").values, dtype=float) if "max_re_lambda" in sl
              else None)
    return wb.Panel(np.asarray(sl.omega.values, dtype=float), np.asarray(sl.c1.values, dtype=float), classes(sl),
                    float(sl.h), float(sl.gamma), int(sl.branch), unstable_tol=UNSTABLE_TOL, max_re=max_re,
                    **_lattice(attrs))


def panel_table(result: wb.PanelResult, panel) -> Any:
    """One panel's curves as an ``xarray.Dataset`` (the layout of the module docstring, one panel)."""
    import xarray as xr

    curves = result.curves
    n = [len(c.points) for c in curves]
    idx = np.repeat(np.arange(len(curves), dtype=np.int32), n)

    def col(attr, dtype=float):
        return np.array([getattr(p, attr) for c in curves for p in c.points], dtype=dtype)

    kind_pt = np.repeat(np.array([c.kind for c in curves], dtype=np.int8), n)
    a = {"units": "1"}
    data = {
        "curve_index": ("point", idx, {"long_name": "index of the curve (dimension curve)", "units": "1"}),
        "branch": ("point", np.full(idx.size, panel.branch, np.int8), {"long_name": "phase-locked branch s", **a}),
        "gamma": ("point", np.full(idx.size, panel.gamma), {"long_name": "damping Gamma", **a}),
        "h": ("point", np.full(idx.size, panel.h), {"long_name": "parametric drive amplitude h", **a}),
        "kind": ("point", kind_pt, {"long_name": "kind of boundary", **_flags(wb.KINDS), **a}),
        "omega": ("point", col("omega"), {"long_name": "drive frequency omega", **a}),
        "c1": ("point", col("c1"), {"long_name": "intra-cell coupling c1", **a}),
        "nu": ("point", col("nu"), {"long_name": "nu_s = omega - s chi", **a}),
        "imag_lambda": ("point", col("imag"), {"long_name": "|Im lambda| of the eigenvalue crossing there "
                                                "(0: exponential; NaN on a fold)", **a}),
        "type": ("point", col("type", np.int8), {"long_name": "type of the boundary at the point",
                                                 **_flags(wb.TYPES), **a}),
        "flag": ("point", col("flag", np.int8), {"long_name": "how the point was found; codim-2 points",
                                                 **_flags(wb.FLAGS), **a}),
        "residual": ("point", col("residual"), {"long_name": "max Re lambda at a stability point, max |G| at a fold "
                                                "(the defining equation's residual)", **a}),
        "curve_branch": ("curve", np.full(len(curves), panel.branch, np.int8), {"long_name": "branch s", **a}),
        "curve_gamma": ("curve", np.full(len(curves), panel.gamma), {"long_name": "Gamma", **a}),
        "curve_h": ("curve", np.full(len(curves), panel.h), {"long_name": "h", **a}),
        "curve_kind": ("curve", np.array([c.kind for c in curves], np.int8), {"long_name": "kind of boundary",
                                                                            **_flags(wb.KINDS), **a}),
        "closed": ("curve", np.array([c.closed for c in curves], np.int8), {"long_name": "1: a closed curve", **a}),
        "start": ("curve", np.array([c.ends[0] for c in curves], np.int8),
                  {"long_name": "how the curve ends at its first point", **_flags(wb.ENDS), **a}),
        "end": ("curve", np.array([c.ends[1] for c in curves], np.int8),
                {"long_name": "how the curve ends at its last point", **_flags(wb.ENDS), **a}),
        "n_points": ("curve", np.array(n, np.int32), {"long_name": "points on the curve", **a}),
        "seed_omega": ("curve", np.array([c.points[0].omega for c in curves]),
                       {"long_name": "omega of the first point (a crossing on a grid edge)", **a}),
        "seed_c1": ("curve", np.array([c.points[0].c1 for c in curves]), {"long_name": "c1 of the first point", **a}),
    }
    ds = xr.Dataset({k: xr.Variable((d,), v, attrs=at) for k, (d, v, at) in data.items()})
    ds.attrs.update({"evaluations": int(result.evaluations), "unresolved_edges": int(result.unresolved_edges),
                     "suspect_points": int(result.suspects),
                     "seconds": float(result.seconds), "panel": panel.name, "method": METHOD})
    return ds


def combine(tables: list, attrs: dict | None = None):
    """The panels' tables in one (curve indices offset), in the order given (plan order)."""
    import xarray as xr

    if not tables:
        raise ValueError("no panel tables to combine")
    points, curves = [], []
    offset = 0
    for t in tables:
        p = t[list(POINT_VARIABLES)].copy()
        p["curve_index"] = p["curve_index"] + np.int32(offset)
        offset += t.sizes.get("curve", 0)
        points.append(p)
        curves.append(t[list(CURVE_VARIABLES)])
    ds = xr.merge([xr.concat(points, dim="point", combine_attrs="drop_conflicts"),
                   xr.concat(curves, dim="curve", combine_attrs="drop_conflicts")], combine_attrs="drop")
    for name in POINT_VARIABLES + CURVE_VARIABLES:
        ds[name].attrs = dict(tables[0][name].attrs)
    ds.attrs = {"title": "traced stability and existence boundaries", "method": METHOD,
                "panels": json.dumps([{"panel": t.attrs.get("panel"), "evaluations": t.attrs.get("evaluations"),
                                       "unresolved_edges": t.attrs.get("unresolved_edges"),
                                       "suspect_points": t.attrs.get("suspect_points"),
                                       "seconds": t.attrs.get("seconds")} for t in tables]),
                **(attrs or {})}
    return ds


def trace_unit(store: str, panel, options: dict[str, Any]):
    """The body of a tracing task: read the panel from the atlas, trace it, return its table."""
    from sweep.store import open_dataset

    ds = open_dataset(store)
    sl = ds.isel(panel.selection).load()
    problem = panel_problem(sl, dict(ds.attrs))
    result = wb.trace_panel(problem, finite_size=options["finite_size"], existence=options["existence"],
                            refine=options["refine"])
    return panel_table(result, panel), result


# --------------------------------------------------------------------------- queries
def _panel_points(bnd, branch: int, gamma: float, h: float):
    m = ((bnd.branch.values == branch) & np.isclose(bnd.gamma.values, gamma, atol=1e-12)
         & np.isclose(bnd.h.values, h, atol=1e-12))
    return np.flatnonzero(m)


def crossings(ds, bnd, *, branch: int, gamma: float, h: float, c1: float | None = None,
              omega: float | None = None) -> list[dict[str, Any]]:
    """Where the class changes along c1 = const (or omega = const): every traced curve crossing that line, solved
    on the line itself (not interpolated): omega (or c1), kind, type and |Im lambda| of each.

    ``ds``: the atlas (lattice attributes and the panel's grid), ``bnd``: its ``boundaries`` table.
    """
    from workers import closed_forms as cf
    from workers.continuation import Continuation
    from workers.problems import PhaseLockedProblem
    from workers.states import START_NU, continuation_settings

    if (c1 is None) == (omega is None):
        raise ValueError("give exactly one of c1 and omega")
    sl = ds.sel(branch=branch, gamma=gamma, h=h).transpose("c1", "omega")
    problem = panel_problem(sl, dict(ds.attrs))
    solver = wb.PanelSolver(problem)
    idx = _panel_points(bnd, branch, gamma, h)
    along_c1 = c1 is not None
    level = float(c1 if along_c1 else omega)
    coord = bnd.c1.values if along_c1 else bnd.omega.values
    curve = bnd.curve_index.values
    half = 0.25 * (solver.domega if along_c1 else solver.dc1)

    def state(w: float, c: float):
        """The state at (w, c) by the continuation from the onset along c (as the atlas computes it)."""
        nu = solver.nu(w)
        if nu <= 0 or c >= problem.c2:
            return None
        lat = solver.lattice(c)
        start = min(START_NU, nu)
        cont = Continuation(PhaseLockedProblem(lat), cf.onset_profile(start, lat.sites, c, problem.c2), start,
                            [nu] if nu > start else [], continuation_settings(problem.tol, problem.max_iter))
        hits = [hit.x for hit in cont]
        if nu <= start:
            return cf.onset_profile(nu, lat.sites, c, problem.c2)
        return hits[0] if hits else None

    out = []
    kinds = {v: k for k, v in wb.KINDS.items()}
    types = {v: k for k, v in wb.TYPES.items()}

    def row(pt_kind: int, pt, curve_index: int) -> dict[str, Any]:
        return {"omega": float(pt.omega), "c1": float(pt.c1), "nu": float(pt.nu), "kind": kinds[pt_kind],
                "type": types[int(pt.type)], "imag_lambda": None if not np.isfinite(pt.imag) else float(pt.imag),
                "curve": curve_index, "residual": float(pt.residual)}

    for a in idx:  # points solved on this very line (grid-edge crossings of a grid row or column)
        if abs(coord[a] - level) < 1e-12:
            pt = wb.BoundaryPoint(bnd.omega.values[a], bnd.c1.values[a], bnd.nu.values[a], bnd.imag_lambda.values[a],
                                  bnd.type.values[a], bnd.flag.values[a], None, bnd.residual.values[a])
            out.append(row(int(bnd.kind.values[a]), pt, int(curve[a])))
    for a, b in zip(idx, idx[1:]):
        if curve[a] != curve[b]:
            continue
        da, db = coord[a] - level, coord[b] - level
        if not da * db < 0:
            continue  # the chord does not cross the line strictly (a point on it was taken above)
        if along_c1:
            lo, hi = sorted((float(bnd.omega.values[a]), float(bnd.omega.values[b])))
            ends = np.linspace(lo - half, hi + half, 5)
            samples = [(float(x), level) for x in ends]
        else:
            lo, hi = sorted((float(bnd.c1.values[a]), float(bnd.c1.values[b])))
            ends = np.linspace(lo - half, min(hi + half, problem.c2 - 1e-9), 5)
            samples = [(level, float(x)) for x in ends]
        kind = int(bnd.kind.values[a])
        states = [state(*q) for q in samples]
        for (pa, sa), (pb, sb) in zip(zip(samples, states), zip(samples[1:], states[1:])):
            pt = None
            if kind == wb.KINDS["existence"]:
                if (sa is None) != (sb is None):
                    seed = (pa, sa) if sa is not None else (pb, sb)
                    pt = solver.fold(pa, pb, (*seed[0], seed[1]), wb.FLAGS["grid_edge"])
            elif sa is not None and sb is not None:
                pt = solver.crossing(pa, pb, (*pa, sa), (*pb, sb), wb.FLAGS["grid_edge"])
            if pt is not None:
                out.append(row(kind, pt, int(curve[a])))
    key = "omega" if along_c1 else "c1"
    out.sort(key=lambda r: r[key])
    # one crossing per curve and place (two chords sharing a point on the line give the same root)
    uniq: list[dict[str, Any]] = []
    for r in out:
        if uniq and abs(uniq[-1][key] - r[key]) < 1e-9 and uniq[-1]["kind"] == r["kind"]:
            continue
        uniq.append(r)
    return uniq


def summary_rows(bnd) -> list[dict[str, Any]]:
    """Per panel: curves of each kind, points, oscillatory / exponential points, codim-2 points."""
    rows = []
    if bnd is None or bnd.sizes.get("curve", 0) == 0:
        return rows
    keys = sorted({(int(b), float(g), float(h)) for b, g, h in zip(bnd.curve_branch.values, bnd.curve_gamma.values,
                                                                   bnd.curve_h.values)}, key=lambda k: (-k[0], k[1:]))
    for b, g, h in keys:
        cm = ((bnd.curve_branch.values == b) & np.isclose(bnd.curve_gamma.values, g)
              & np.isclose(bnd.curve_h.values, h))
        pm = (bnd.branch.values == b) & np.isclose(bnd.gamma.values, g) & np.isclose(bnd.h.values, h)
        kind = bnd.curve_kind.values[cm]
        flags = bnd.flag.values[pm]
        types = bnd.type.values[pm]
        rows.append({"branch": b, "gamma": g, "h": h,
                     "stability_curves": int((kind == wb.KINDS["stability"]).sum()),
                     "finite_size_curves": int((kind == wb.KINDS["finite_size"]).sum()),
                     "existence_curves": int((kind == wb.KINDS["existence"]).sum()),
                     "points": int(pm.sum()),
                     "oscillatory_points": int((types == wb.TYPES["oscillatory"]).sum()),
                     "exponential_points": int((types == wb.TYPES["exponential"]).sum()),
                     "type_changes": int((flags == wb.FLAGS["type_change"]).sum()),
                     "band_edge_points": int((flags == wb.FLAGS["band_edge"]).sum())})
    return rows
