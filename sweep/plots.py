"""Figures drawn from the atlas: max Re lambda heatmaps (Fig. 5), P versus omega (Fig. 3), the zero-state
spectrum (Fig. 2) and the conservative stability chart over (nu, c1).

Every drawing function takes the atlas (an ``xarray.Dataset`` with the DESIGN.md schema, as returned by
``sweep.open_atlas``), selects one (branch, gamma, h) slice with :func:`select`, and returns a small
record of what it handed to matplotlib (the artists and the arrays), so that a test can check that the
figure shows exactly ``ds.sel(...)``.

Figures are made with :class:`matplotlib.figure.Figure` directly (no pyplot state, no GUI backend), and
saved by :func:`save_figure` with the metadata that would change from run to run stripped, so that the
same atlas gives the same file.

Stability (PHYSICS.md section 5): driven-damped stable iff max Re lambda < tol, conservative (h = Gamma = 0)
stable iff max Re lambda <= tol, with the one tolerance ``workers.verdict.STABILITY_TOL`` (written on every
figure that uses it). Which instabilities are finite-size artefacts of the lattice is the atlas's ``verdict``
(the growth rate on larger lattices), never the mode localization, which is a diagnostic only.

The sign of h is not physics (PHYSICS.md section 3): the atlas at -h equals +h on the same branch. The
paper's h = +0.05 panels are branch s = +1 and its h = -0.05 panels are branch s = -1; panels here are
labelled with s as well as (Gamma, h).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import xarray as xr
from matplotlib.colors import CenteredNorm, ListedColormap, SymLogNorm
from matplotlib.figure import Figure
from matplotlib.patches import Patch

from sweep.errors import InputError
from workers import closed_forms as cf
from workers import status as st
from workers import verdict as vd
from workers.lattice import linearization_dense, make_lattice

__all__ = [
    "STABILITY_TOL",
    "LOCALIZATION_THRESHOLD",
    "IMAG_TOL",
    "SYMLOG_LINTHRESH",
    "SIGN_NOTE",
    "CHART_CLASSES",
    "select",
    "is_conservative",
    "stable_mask",
    "unstable_mask",
    "chart_classes",
    "make_norm",
    "heatmap_legend_handles",
    "existence_boundary",
    "panel_label",
    "HeatmapDrawn",
    "PowerDrawn",
    "ZeroSpectrumDrawn",
    "ChartDrawn",
    "plot_heatmap",
    "plot_power",
    "plot_zero_spectrum",
    "plot_stability_chart",
    "heatmap_figure",
    "power_figure",
    "zero_spectrum_figure",
    "chart_figure",
    "save_figure",
    "draw_boundaries",
    "boundary_legend_handles",
    "BOUNDARY_STYLES",
]

STABILITY_TOL = vd.STABILITY_TOL  # the one stability tolerance (workers.verdict), not a copy
LOCALIZATION_THRESHOLD = 0.5  # a uniform state holds 0.25 of its power in the first quarter of the lattice
IMAG_TOL = 1e-6  # |Im lambda| below this: an exponential (real) instability
SYMLOG_LINTHRESH = 1e-4  # the heatmaps' colour scale is linear within +-1e-4, logarithmic beyond
SIGN_NOTE = ("The sign of h is not physics (psi -> i psi maps h to -h, branch s to s): the atlas at -h equals "
             "+h on the same branch. The paper's h = +0.05 panels are branch s = +1, its h = -0.05 panels s = -1.")

CMAP = "RdBu_r"
GREY_BELOW_ONSET = "0.8"  # no nontrivial state (nu_s <= 0): light
GREY_NOT_OK = "0.45"  # computed but no state (not converged, branch ended, failed, ...): mid grey
STATUS_CMAP = ListedColormap([GREY_BELOW_ONSET, GREY_NOT_OK])
HATCHES = ("....", "////", "xxxx")  # finite-size instability, delocalized state, unresolved instability


# --------------------------------------------------------------------------- selection and classification
def _pick(ds: xr.Dataset, dim: str, value):
    """The coordinate value of ``dim`` matching ``value`` (to 1e-9), or the only one if ``value`` is None."""
    coord = ds[dim].values
    if value is None:
        if coord.size == 1:
            return coord[0].item()
        raise InputError(f"`{dim}` must be given: the atlas has {dim} = {_fmt_values(coord)}.")
    hit = np.flatnonzero(np.abs(coord - float(value)) <= 1e-9 * max(1.0, abs(float(value))))
    if hit.size == 0:
        raise InputError(f"`{dim}` = {value:g} is not in the atlas (allowed: {_fmt_values(coord)}).")
    return coord[hit[0]].item()


def _fmt_values(coord) -> str:
    vals = [f"{v:g}" for v in np.asarray(coord)[:8]]
    return "[" + ", ".join(vals) + (", ...]" if np.size(coord) > 8 else "]")


def select(ds: xr.Dataset, *, branch=None, gamma=None, h=None, c1=None) -> xr.Dataset:
    """``ds.sel`` of one (branch, gamma, h) slice (and one c1, if given), with exact coordinate values.

    A dimension with a single value may be omitted; a value not in the atlas is an
    :class:`~sweep.errors.InputError` listing the allowed values.
    """
    index = {"branch": _pick(ds, "branch", branch), "gamma": _pick(ds, "gamma", gamma), "h": _pick(ds, "h", h)}
    if c1 is not None:
        index["c1"] = _pick(ds, "c1", c1)
    return ds.sel(index)


def _verdict(sl: xr.Dataset) -> np.ndarray:
    """The verdict codes of a slice (all ``not_computed`` for an atlas written before the verdict existed)."""
    if "verdict" in sl.data_vars:
        return np.asarray(sl["verdict"].values)
    return np.zeros(sl["status"].shape, dtype=np.int8)


def is_conservative(gamma: float, h: float) -> bool:
    return gamma == 0.0 and h == 0.0


def stable_mask(max_re_lambda, gamma: float, h: float, tol: float = STABILITY_TOL) -> np.ndarray:
    """Spectral stability (PHYSICS.md section 5): max Re lambda < tol, or <= tol when conservative.

    NaN (no state) is neither stable nor unstable: False here, and False in ``unstable_mask``.
    """
    m = np.asarray(max_re_lambda, dtype=float)
    with np.errstate(invalid="ignore"):
        return (m <= tol) if is_conservative(gamma, h) else (m < tol)


def unstable_mask(max_re_lambda, gamma: float, h: float, tol: float = STABILITY_TOL) -> np.ndarray:
    m = np.asarray(max_re_lambda, dtype=float)
    return np.isfinite(m) & ~stable_mask(m, gamma, h, tol)


def existence_boundary(c1, *, c2: float, h: float, gamma: float, branch: int) -> tuple[np.ndarray, np.ndarray]:
    """omega of the analytic existence region's edges 0 < nu_s < |c2 - c1|, for each c1.

    Returns (omega_onset, omega_band): omega = s chi (onset, eq:omega_c_numerics) and
    omega = s chi + |c2 - c1| (where the paper's approximation breaks down, L_s -> 1).
    """
    c1 = np.asarray(c1, dtype=float)
    w0 = cf.onset_omega(h, gamma, branch)
    return np.full_like(c1, w0), w0 + np.abs(c2 - c1)


def panel_label(branch: int, gamma: float, h: float, c1: float | None = None, omega: float | None = None) -> str:
    text = f"s = {int(branch):+d}, (Γ, h) = ({gamma:g}, {h:g})"
    if is_conservative(gamma, h):
        text = f"conservative, (Γ, h) = ({gamma:g}, {h:g})"
    if c1 is not None:
        text += f", c1 = {c1:g}"
    if omega is not None:
        text += f", ω = {omega:g}"
    return text


def _lattice_attrs(ds: xr.Dataset) -> dict:
    """cells, c2, boundary of the atlas (global attributes; DESIGN.md)."""
    out = {"cells": 50, "c2": 1.0, "boundary": "paper"}
    for key in out:
        for name in (key, f"lattice_{key}"):
            if name in ds.attrs:
                out[key] = type(out[key])(ds.attrs[name])
    lat = ds.attrs.get("lattice")
    if isinstance(lat, str):
        import json

        try:
            lat = json.loads(lat)
        except ValueError:
            lat = None
    if isinstance(lat, dict):
        for key in out:
            if key in lat:
                out[key] = type(out[key])(lat[key])
    return out


def _hatch(ax, x: np.ndarray, y: np.ndarray, mask: np.ndarray, hatch: str):
    """Hatch the region where ``mask`` is True, without fill.

    A filled contour of the 0/1 mask at 0.5: a few merged polygons whose edges run half-way between grid
    points (the cell edges of the heatmap), cheap to render; per-cell hatching of thousands of cells took
    tens of seconds per PNG. Grids thinner than 2 x 2 fall back to hatching cells.
    """
    if not mask.any():
        return None
    if min(mask.shape) >= 2:
        return ax.contourf(x, y, mask.astype(float), levels=[0.5, 1.5], colors="none", hatches=[hatch])
    coll = ax.pcolor(_edges(x), _edges(y), np.ma.masked_array(np.ones(mask.shape), mask=~mask), shading="flat")
    coll.set_facecolor("none")
    coll.set_edgecolor("0.15")
    coll.set_linewidth(0.0)
    coll.set_hatch(hatch)
    return coll


def make_norm(halfrange: float, scale: str = "symlog", linthresh: float = SYMLOG_LINTHRESH):
    """Diverging norm centred at zero: ``"symlog"`` (linear within +-linthresh, so that weak instabilities
    of 1e-3 are visibly red next to the stable white/blue) or ``"linear"``."""
    halfrange = float(halfrange) if halfrange and np.isfinite(halfrange) else 1.0
    if scale == "linear":
        return CenteredNorm(vcenter=0.0, halfrange=halfrange)
    if scale == "symlog":
        return SymLogNorm(linthresh=linthresh, linscale=0.5, vmin=-halfrange, vmax=halfrange, base=10)
    raise InputError(f"`scale` must be 'symlog' or 'linear' (got {scale!r}).")


def _edges(x: np.ndarray) -> np.ndarray:
    """Cell edges around the points x (midpoints; half a step beyond the ends)."""
    x = np.asarray(x, dtype=float)
    if x.size == 1:
        return np.array([x[0] - 0.5, x[0] + 0.5])
    mid = 0.5 * (x[1:] + x[:-1])
    return np.concatenate([[2 * x[0] - mid[0]], mid, [2 * x[-1] - mid[-1]]])


# --------------------------------------------------------------------------- Fig. 5: heatmap
@dataclass
class HeatmapDrawn:
    """What :func:`plot_heatmap` handed to matplotlib; ``data`` is the ``ds.sel`` slice drawn."""

    ax: object
    data: xr.Dataset
    x: np.ndarray  # omega (or nu) of the columns
    values: np.ndarray  # max_re_lambda, shape (c1, x), NaN where status is not ok
    mesh: object  # the QuadMesh of max Re lambda
    status_mesh: object  # the grey layer: 0 below onset, 1 other non-ok status, masked where ok
    status_layer: np.ma.MaskedArray
    stable: np.ndarray
    hatched: dict[str, np.ndarray] = field(default_factory=dict)  # "finite_size", "delocalized", "unresolved"
    boundary: dict[str, object] = field(default_factory=dict)  # "onset", "band" -> Line2D
    norm: object = None
    traced: dict = field(default_factory=dict)  # (kind, type) -> Line2D of the traced boundaries


# traced boundaries (sweep.boundaries): the type as line style
BOUNDARY_STYLES = {
    ("stability", "exponential"): {"color": "k", "ls": "-", "lw": 1.3},
    ("stability", "oscillatory"): {"color": "k", "ls": (0, (5, 1.5, 1, 1.5)), "lw": 1.3},
    ("finite_size", "exponential"): {"color": "0.35", "ls": "-", "lw": 0.7},
    ("finite_size", "oscillatory"): {"color": "0.35", "ls": (0, (1, 1.2)), "lw": 0.9},
    ("existence", "fold"): {"color": "tab:green", "ls": "-", "lw": 1.3},
}
BOUNDARY_LABELS = {("stability", "exponential"): "stability boundary, exponential (real λ through 0)",
                   ("stability", "oscillatory"): "stability boundary, oscillatory (complex pair crossing)",
                   ("finite_size", "exponential"): "finite-size boundary, exponential",
                   ("finite_size", "oscillatory"): "finite-size boundary, oscillatory",
                   ("existence", "fold"): "existence boundary (fold of the branch)"}


def draw_boundaries(ax, bnd, *, branch: int, gamma: float, h: float, x: str = "omega") -> dict[tuple, list]:
    """Draw the traced curves of one panel (a ``boundaries`` table of :mod:`sweep.boundaries`) on ``ax``.

    Each curve is cut into runs of one type, each drawn in its style (``BOUNDARY_STYLES``); codim-2 points:
    circles where the type changes, squares where a curve meets the band edge. Returns (kind, type) -> lines.
    """
    from workers import boundaries as wb

    kinds = {v: k for k, v in wb.KINDS.items()}
    types = {v: k for k, v in wb.TYPES.items()}
    out: dict[tuple, list] = {}
    if bnd is None or bnd.sizes.get("point", 0) == 0:
        return out
    m = ((bnd.branch.values == branch) & np.isclose(bnd.gamma.values, gamma, atol=1e-12)
         & np.isclose(bnd.h.values, h, atol=1e-12))
    idx = np.flatnonzero(m)
    if idx.size == 0:
        return out
    xs = bnd.omega.values if x == "omega" else bnd.nu.values
    ys = bnd.c1.values
    curve, typ, flag = bnd.curve_index.values, bnd.type.values, bnd.flag.values
    closed = bnd.closed.values
    for k in np.unique(curve[idx]):
        pts = idx[curve[idx] == k]
        kind = kinds[int(bnd.kind.values[pts[0]])]
        if closed[k]:
            pts = np.append(pts, pts[0])
        start = 0
        for i in range(1, len(pts) + 1):
            if i == len(pts) or typ[pts[i]] != typ[pts[start]]:
                run = pts[start:min(i + 1, len(pts))]
                key = (kind, types[int(typ[pts[start]])])
                (line,) = ax.plot(xs[run], ys[run], **BOUNDARY_STYLES.get(key, {"color": "k"}))
                out.setdefault(key, []).append(line)
                start = i
    for code, marker in ((wb.FLAGS["type_change"], "o"), (wb.FLAGS["band_edge"], "s")):
        sel = idx[flag[idx] == code]
        if sel.size:
            out.setdefault(("codim2", marker), []).append(
                ax.plot(xs[sel], ys[sel], marker, ms=4.5, mfc="w", mec="k", mew=0.9, ls="none")[0])
    return out


def boundary_legend_handles(drawn: list[dict]) -> list:
    """Legend entries for the (kind, type) styles that appear in any of ``drawn``."""
    from matplotlib.lines import Line2D

    keys = [k for k in BOUNDARY_STYLES if any(k in d for d in drawn)]
    handles = [Line2D([], [], label=BOUNDARY_LABELS[k], **BOUNDARY_STYLES[k]) for k in keys]
    if any(("codim2", "o") in d for d in drawn):
        handles.append(Line2D([], [], marker="o", ls="none", mfc="w", mec="k", label="type change (codim 2)"))
    if any(("codim2", "s") in d for d in drawn):
        handles.append(Line2D([], [], marker="s", ls="none", mfc="w", mec="k", label="meets the band edge"))
    return handles


def plot_heatmap(ds: xr.Dataset, *, branch=None, gamma=None, h=None, ax=None, x: str = "omega",
                 norm=None, scale: str = "symlog", tol: float = STABILITY_TOL,
                 threshold: float = LOCALIZATION_THRESHOLD, colorbar: bool = True, legend: bool = True,
                 title: str | None = None, boundaries=None) -> HeatmapDrawn:
    """max Re lambda over (omega, c1) for one (branch, Gamma, h): the paper's Fig. 5 panel.

    Diverging ``RdBu_r`` centred at zero (blue stable, red unstable); the black contour is the stability
    boundary max Re lambda = tol; grey marks points without a state (light: below onset, darker: any
    other status); dots hatch finite-size instabilities (the atlas's ``verdict`` is ``finite_size``: the growth
    rate falls toward zero as the lattice grows, PHYSICS.md section 5), crosses unresolved ones, slashes
    delocalized states (localization < ``threshold``). The dashed lines are the analytic existence region
    0 < nu_s < |c2 - c1|.
    ``x="nu"`` draws over nu_s = omega - s chi instead of omega. ``boundaries``: a traced ``boundaries``
    table (:func:`sweep.store.open_boundaries`): its curves are drawn instead of the grid contour.
    """
    if ax is None:
        ax = Figure(figsize=(5.0, 4.0), layout="constrained").subplots()
    sl = select(ds, branch=branch, gamma=gamma, h=h).transpose("c1", "omega")
    b, g, hh = int(sl.branch), float(sl.gamma), float(sl.h)
    lat = _lattice_attrs(ds)
    omega = sl.omega.values
    xs = omega if x == "omega" else np.asarray(cf.nu_of_omega(omega, hh, g, b))
    c1 = sl.c1.values
    status = sl.status.values
    ok = status == st.OK
    values = np.where(ok, sl.max_re_lambda.values, np.nan)
    # the grey layer first, then the heatmap on top with NaN transparent
    layer = np.ma.masked_array(np.where(status == st.BELOW_ONSET, 0, 1), mask=ok)
    status_mesh = ax.pcolormesh(_edges(xs), _edges(c1), layer, cmap=STATUS_CMAP, vmin=0, vmax=1,
                                shading="flat", rasterized=True)
    if norm is None:
        norm = make_norm(np.nanmax(np.abs(values)) if np.isfinite(values).any() else 1.0, scale)
    mesh = ax.pcolormesh(_edges(xs), _edges(c1), np.ma.masked_invalid(values), cmap=CMAP, norm=norm,
                         shading="flat", rasterized=True)
    stable = stable_mask(values, g, hh, tol) & ok
    unstable = unstable_mask(values, g, hh, tol) & ok
    traced = {}
    if boundaries is not None:
        traced = draw_boundaries(ax, boundaries, branch=b, gamma=g, h=hh, x=x)
    elif stable.any() and unstable.any() and min(stable.shape) > 1:
        ax.contour(xs, c1, np.ma.masked_array(stable.astype(float), mask=~ok), levels=[0.5], colors="k",
                   linewidths=0.8)
    verdict = _verdict(sl)
    hatched = {
        "finite_size": ok & (verdict == vd.FINITE_SIZE),
        "delocalized": ok & (sl.localization.values < threshold),
        "unresolved": ok & (verdict == vd.UNRESOLVED),
    }
    for mask, hatch in zip(hatched.values(), HATCHES):
        _hatch(ax, xs, c1, mask, hatch)
    c1_line = np.linspace(c1.min(), min(c1.max(), lat["c2"]), 200)
    w_on, w_band = existence_boundary(c1_line, c2=lat["c2"], h=hh, gamma=g, branch=b)
    if x == "nu":
        w_on, w_band = cf.nu_of_omega(w_on, hh, g, b), cf.nu_of_omega(w_band, hh, g, b)
    (l_on,) = ax.plot(w_on, c1_line, "--", color="k", lw=1.0)
    (l_band,) = ax.plot(w_band, c1_line, "--", color="k", lw=1.0)
    ax.set_xlim(_edges(xs)[[0, -1]])
    ax.set_ylim(_edges(c1)[[0, -1]])
    ax.set_xlabel("ω" if x == "omega" else "ν_s = ω − sχ")
    ax.set_ylabel("c1")
    ax.set_title(title if title is not None else panel_label(b, g, hh), fontsize=9)
    if colorbar:
        ax.figure.colorbar(mesh, ax=ax, label="max Re λ", shrink=0.9)
    if legend:
        ax.legend(handles=heatmap_legend_handles(threshold), loc="upper center", bbox_to_anchor=(0.5, -0.14),
                  ncol=2, fontsize=6.5, frameon=False)
    return HeatmapDrawn(ax, sl, xs, values, mesh, status_mesh, layer, stable, hatched,
                        {"onset": l_on, "band": l_band}, norm, traced)


def heatmap_legend_handles(threshold: float = LOCALIZATION_THRESHOLD) -> list[Patch]:
    return [Patch(facecolor=GREY_BELOW_ONSET, edgecolor="0.6", label="below onset (no state)"),
            Patch(facecolor=GREY_NOT_OK, label="no state (not converged, ...)"),
            Patch(facecolor="none", edgecolor="k", hatch=HATCHES[0],
                  label="finite-size instability (rate falls on larger lattices)"),
            Patch(facecolor="none", edgecolor="k", hatch=HATCHES[1],
                  label=f"delocalized state (localization < {threshold:g})"),
            Patch(facecolor="none", edgecolor="k", hatch=HATCHES[2],
                  label="unresolved instability (the lattices tried do not settle it)")]


def heatmap_figure(panels, *, tol: float = STABILITY_TOL, x: str = "omega", labels=None, scale: str = "symlog",
                   suptitle: str | None = None, note: str | None = SIGN_NOTE,
                   boundaries=None) -> tuple[Figure, list[HeatmapDrawn]]:
    """Heatmaps side by side with one shared colour scale centred at zero.

    ``panels`` is a list of (ds, dict(branch=, gamma=, h=)); ``labels`` optional panel letters;
    ``boundaries``: a list (one per panel) of traced ``boundaries`` tables (or None: the grid contour).
    """
    slices = [select(ds, **sel) for ds, sel in panels]
    half = 0.0
    for sl in slices:
        v = np.where(sl.status.values == st.OK, sl.max_re_lambda.values, np.nan)
        if np.isfinite(v).any():
            half = max(half, float(np.nanmax(np.abs(v))))
    norm = make_norm(half, scale)
    fig = Figure(figsize=(4.6 * len(panels) + 0.8, 4.6), layout="constrained")
    axes = np.atleast_1d(fig.subplots(1, len(panels), sharey=True))
    drawn = []
    for i, ((ds, sel), ax) in enumerate(zip(panels, axes)):
        traced = boundaries[i] if boundaries is not None else None
        d = plot_heatmap(ds, ax=ax, norm=norm, tol=tol, x=x, colorbar=False, legend=False, boundaries=traced, **sel)
        if labels:
            ax.set_title(f"({labels[i]}) " + ax.get_title(), fontsize=9)
        drawn.append(d)
    fig.colorbar(drawn[0].mesh, ax=list(axes), label=f"max Re λ ({scale} scale)", shrink=0.9)
    traced = [d.traced for d in drawn if d.traced]
    fig.legend(handles=heatmap_legend_handles() + boundary_legend_handles(traced), loc="outside upper center",
               ncol=4, fontsize=7, frameon=False)
    line = ("Black lines: the traced stability boundaries (max Re λ = 0 solved to Newton tolerance; solid "
            "exponential, dash-dotted oscillatory)" if boundaries is not None else
            f"Black contour: stability boundary (max Re λ = {tol:g})")
    if boundaries is not None and any(b is None for b in boundaries):
        line += f"; a panel without traced curves: the grid contour (max Re λ = {tol:g})"
    _footer(fig, suptitle, note, f"{line}; thin dashed: the analytic existence region 0 < ν_s < |c2 − c1|, "
            "ν_s = ω − sχ.")
    return fig, drawn


def _footer(fig: Figure, suptitle, note, extra=None) -> None:
    if suptitle:
        fig.suptitle(suptitle, fontsize=10)
    text = "\n".join(t for t in (extra, note) if t)
    if text:
        fig.supxlabel(text, fontsize=6.5)  # layout-managed, so it never overlaps the axes


# --------------------------------------------------------------------------- Fig. 3: power line
@dataclass
class PowerDrawn:
    ax: object
    data: xr.Dataset  # the ds.sel(branch, gamma, h, c1) line drawn
    omega: np.ndarray
    stable_line: object  # Line2D, y = power where stable else NaN
    unstable_line: object  # Line2D, y = power where unstable else NaN
    paper_line: object  # Line2D, y = power_paper
    slope_line: object  # Line2D, P = slope * nu_s near onset
    slope: float
    stable: np.ndarray
    finite_size: np.ndarray  # the verdict says finite_size (rug of ticks at the bottom)
    delocalized: np.ndarray  # localization < threshold (rug of ticks at the top)
    inset: object = None  # the zoom on the onset, with the same three curves


def plot_power(ds: xr.Dataset, *, branch=None, gamma=None, h=None, c1=None, ax=None, tol: float = STABILITY_TOL,
               threshold: float = LOCALIZATION_THRESHOLD, slope_range: float = 0.15, inset: bool = True,
               title: str | None = None, legend: bool = True) -> PowerDrawn:
    """P versus omega along one atlas line: the paper's Fig. 3 panel.

    Solid: the numerical branch, blue where stable, red where unstable (tolerance ``tol``); dashed: the
    paper's approximation ``power_paper`` (eq:power_edge_approx); dash-dotted: the exact onset slope
    P = (c1^2 + c2^2) / (c2^2 - c1^2) nu_s (PHYSICS.md section 4) for 0 < nu_s < ``slope_range``.
    Ticks along the bottom mark finite-size instabilities (the atlas's ``verdict``), along the top
    delocalized states (localization < ``threshold``). The inset zooms on the onset, where the paper's
    curve sits below the exact slope by 1 / (1 + rho^2).
    """
    c1 = _pick(ds, "c1", c1)  # one omega line: c1 must be given unless the atlas has only one
    if ax is None:
        ax = Figure(figsize=(4.5, 3.6), layout="constrained").subplots()
    sl = select(ds, branch=branch, gamma=gamma, h=h, c1=c1)
    b, g, hh, c = int(sl.branch), float(sl.gamma), float(sl.h), float(sl.c1)
    lat = _lattice_attrs(ds)
    omega = sl.omega.values
    ok = sl.status.values == st.OK
    power = np.where(ok, sl.power.values, np.nan)
    stable = stable_mask(sl.max_re_lambda.values, g, hh, tol) & ok
    unstable = ok & ~stable
    finite = unstable & (_verdict(sl) == vd.FINITE_SIZE)
    deloc = ok & (sl.localization.values < threshold)
    slope = cf.onset_slope(c, lat["c2"])
    w0 = cf.onset_omega(hh, g, b)
    nu_line = np.linspace(0.0, slope_range, 50)
    lines = []
    for target in (ax, None):
        if target is None:
            if not inset or not ok.any():
                break
            target = ax.inset_axes([0.09, 0.5, 0.36, 0.36])
        (l_st,) = target.plot(omega, np.where(stable, power, np.nan), "-", color="tab:blue", lw=1.6, marker=".",
                              ms=2, label="stable")
        (l_un,) = target.plot(omega, np.where(unstable, power, np.nan), "-", color="tab:red", lw=1.6, marker=".",
                              ms=2, label="unstable")
        (l_pp,) = target.plot(omega, sl.power_paper.values, "--", color="k", lw=1.0, label="paper's approximation")
        (l_sl,) = target.plot(w0 + nu_line, slope * nu_line, "-.", color="tab:green", lw=1.0,
                              label=f"exact onset slope {slope:.3g}")
        lines.append((l_st, l_un, l_pp, l_sl))
    ax_inset = None
    if len(lines) == 2:
        ax_inset = lines[1][0].axes
        ax_inset.set_xlim(w0 - 0.005, w0 + 0.06)
        ax_inset.set_ylim(0, 1.15 * slope * 0.06)
        ax_inset.tick_params(labelsize=6)
        ax_inset.set_title("onset", fontsize=6, pad=2)
    l_st, l_un, l_pp, l_sl = lines[0]
    ax.axvline(w0, color="0.6", lw=0.6, ls=":")
    ax.axvline(w0 + abs(lat["c2"] - c), color="0.6", lw=0.6, ls=":")
    if finite.any():
        ax.plot(omega[finite], np.zeros(finite.sum()), "|", color="0.3", ms=6, mew=0.8,
                transform=ax.get_xaxis_transform(), clip_on=False, label="finite-size instability")
    if deloc.any():
        ax.plot(omega[deloc], np.ones(deloc.sum()), "|", color="tab:purple", ms=6, mew=0.8,
                transform=ax.get_xaxis_transform(), clip_on=False, label="delocalized state")
    # the edge-soliton branch sets the scale; the delocalized continuation may leave through the top
    localized = ok & ~deloc
    top = np.nanmax(power[localized]) * 1.6 if localized.any() else (np.nanmax(power) if ok.any() else 1.0)
    ax.set_ylim(0, top)
    ax.set_xlim(omega[0], omega[-1])
    ax.set(xlabel="ω", ylabel="P = Σ|ψ_n|²")
    ax.set_title(title if title is not None else panel_label(b, g, hh, c1=c), fontsize=9)
    if legend:
        ax.legend(fontsize=6.5, loc="lower right", title=f"stable: max Re λ {'≤' if is_conservative(g, hh) else '<'} "
                  f"{tol:g}", title_fontsize=6.5, framealpha=0.9)
    return PowerDrawn(ax, sl, omega, l_st, l_un, l_pp, l_sl, slope, stable, finite, deloc, ax_inset)


def power_figure(panels, *, tol: float = STABILITY_TOL, labels=None, suptitle=None,
                 note: str | None = SIGN_NOTE) -> tuple[Figure, list[PowerDrawn]]:
    """P(omega) panels side by side; ``panels`` is a list of (ds, dict(branch=, gamma=, h=, c1=))."""
    fig = Figure(figsize=(4.3 * len(panels), 3.8), layout="constrained")
    axes = np.atleast_1d(fig.subplots(1, len(panels)))
    drawn = []
    for i, ((ds, sel), ax) in enumerate(zip(panels, axes)):
        d = plot_power(ds, ax=ax, tol=tol, **sel)
        if labels:
            ax.set_title(f"({labels[i]}) " + ax.get_title(), fontsize=9)
        drawn.append(d)
    _footer(fig, suptitle, note, "dotted verticals: onset ω = sχ and ω = sχ + |c2 − c1|")
    return fig, drawn


# --------------------------------------------------------------------------- Fig. 2: zero-state spectrum
@dataclass
class ZeroSpectrumDrawn:
    ax: object
    eigenvalues: np.ndarray  # of the finite lattice's linearization at psi = 0
    bands: np.ndarray  # closed-form essential spectrum, (4, k)
    edge: np.ndarray  # closed-form edge eigenvalues


def plot_zero_spectrum(*, omega: float, c1: float, h: float, gamma: float, c2: float = 1.0, cells: int = 50,
                       boundary: str = "paper", ax=None, title: str | None = None) -> ZeroSpectrumDrawn:
    """Spectrum of the linearization about psi = 0 (the paper's Fig. 2).

    Dots: eigenvalues of the finite lattice (``workers.lattice.linearization_dense`` at psi = 0);
    lines: the essential spectrum eq:essential_spectrum; open circles: the edge eigenvalues
    eq:edge_eigs_zero, -Gamma +- sqrt(h^2 - omega^2).
    """
    if ax is None:
        ax = Figure(figsize=(4.2, 3.8), layout="constrained").subplots()
    lat = make_lattice(cells, c1, c2, boundary)
    lam = np.linalg.eigvals(linearization_dense(np.zeros(2 * lat.sites), lat, omega, gamma, h))
    bands = cf.essential_spectrum(omega, c1, c2, h, gamma)
    edge = cf.edge_eigenvalues_zero(omega, h, gamma)
    for i, band in enumerate(bands):
        ax.plot(band.real, band.imag, "-", color="tab:blue", lw=2.5, alpha=0.35,
                label="essential spectrum" if i == 0 else None)
    ax.plot(lam.real, lam.imag, ".", color="k", ms=3, label=f"finite lattice ({lat.sites} sites)")
    ax.plot(edge.real, edge.imag, "o", mfc="none", mec="tab:red", ms=9, mew=1.4, label="edge eigenvalues")
    ax.axvline(0.0, color="0.6", lw=0.6)
    if gamma:
        ax.axvline(-gamma, color="0.6", lw=0.6, ls="--")
    ax.set(xlabel="Re λ", ylabel="Im λ")
    ax.set_title(title if title is not None else f"ψ = 0, (Γ, h) = ({gamma:g}, {h:g}), c1 = {c1:g}, ω = {omega:g}",
                 fontsize=9)
    ax.legend(fontsize=7, loc="upper right")
    return ZeroSpectrumDrawn(ax, lam, bands, edge)


def zero_spectrum_figure(cases, *, c2: float = 1.0, cells: int = 50, boundary: str = "paper",
                         labels=None) -> tuple[Figure, list[ZeroSpectrumDrawn]]:
    """``cases``: a list of dict(omega=, c1=, h=, gamma=)."""
    fig = Figure(figsize=(4.2 * len(cases), 3.9), layout="constrained")
    axes = np.atleast_1d(fig.subplots(1, len(cases)))
    drawn = []
    for i, (case, ax) in enumerate(zip(cases, axes)):
        d = plot_zero_spectrum(ax=ax, c2=c2, cells=cells, boundary=boundary, **case)
        if labels:
            ax.set_title(f"({labels[i]}) " + ax.get_title(), fontsize=9)
        drawn.append(d)
    return fig, drawn


# --------------------------------------------------------------------------- conservative chart over (nu, c1)
CHART_CLASSES = {0: "no state", 1: "stable", 2: "oscillatory instability (complex pair)",
                 3: "exponential instability (real λ)"}
CHART_CMAP = ListedColormap(["0.8", "tab:blue", "tab:orange", "tab:red"])


@dataclass
class ChartDrawn:
    ax: object
    data: xr.Dataset
    nu: np.ndarray
    classes: np.ndarray  # (c1, nu) ints of CHART_CLASSES
    mesh: object
    hatched: dict[str, np.ndarray]


def chart_classes(sl: xr.Dataset, tol: float = STABILITY_TOL, imag_tol: float = IMAG_TOL) -> np.ndarray:
    """0 no state, 1 stable, 2 oscillatory (|Im lambda| > imag_tol), 3 exponential instability."""
    g, hh = float(sl.gamma), float(sl.h)
    ok = sl.status.values == st.OK
    m = sl.max_re_lambda.values
    stable = stable_mask(m, g, hh, tol) & ok
    osc = sl.leading_imag.values > imag_tol
    return np.where(~ok, 0, np.where(stable, 1, np.where(osc, 2, 3))).astype(int)


def plot_stability_chart(ds: xr.Dataset, *, branch=None, gamma=None, h=None, ax=None, tol: float = STABILITY_TOL,
                         threshold: float = LOCALIZATION_THRESHOLD, title: str | None = None) -> ChartDrawn:
    """Stability classes over (nu_s, c1): stable / oscillatory / exponential, hatched where the
    instability is finite-size (the verdict) or the state is delocalized; dashed: nu = |c2 - c1| (band edge)."""
    if ax is None:
        ax = Figure(figsize=(5.6, 4.4), layout="constrained").subplots()
    sl = select(ds, branch=branch, gamma=gamma, h=h).transpose("c1", "omega")
    b, g, hh = int(sl.branch), float(sl.gamma), float(sl.h)
    lat = _lattice_attrs(ds)
    nu = np.asarray(cf.nu_of_omega(sl.omega.values, hh, g, b))
    c1 = sl.c1.values
    classes = chart_classes(sl, tol)
    mesh = ax.pcolormesh(_edges(nu), _edges(c1), classes, cmap=CHART_CMAP, vmin=-0.5, vmax=3.5, shading="flat",
                         rasterized=True)
    ok = classes > 0
    unstable = classes >= 2
    verdict = _verdict(sl)
    hatched = {"finite_size": unstable & (verdict == vd.FINITE_SIZE),
               "delocalized": ok & (sl.localization.values < threshold),
               "unresolved": unstable & (verdict == vd.UNRESOLVED)}
    for mask, hatch in zip(hatched.values(), HATCHES):
        _hatch(ax, nu, c1, mask, hatch)
    c1_line = np.linspace(c1.min(), min(c1.max(), lat["c2"]), 200)
    ax.plot(np.abs(lat["c2"] - c1_line), c1_line, "--", color="k", lw=1.0)
    ax.set_xlim(_edges(nu)[[0, -1]])
    ax.set_ylim(_edges(c1)[[0, -1]])
    ax.set(xlabel="ν" if is_conservative(g, hh) else "ν_s", ylabel="c1")
    ax.set_title(title if title is not None else panel_label(b, g, hh), fontsize=9)
    handles = [Patch(facecolor=CHART_CMAP(k), label=lab) for k, lab in CHART_CLASSES.items()]
    handles += [Patch(facecolor="none", edgecolor="k", hatch=HATCHES[0], label="finite-size (verdict)"),
                Patch(facecolor="none", edgecolor="k", hatch=HATCHES[1], label=f"delocalized (loc. < {threshold:g})"),
                Patch(facecolor="none", edgecolor="k", hatch=HATCHES[2], label="unresolved (verdict)")]
    ax.legend(handles=handles, fontsize=6.5, loc="upper center", bbox_to_anchor=(0.5, -0.12), ncol=3, frameon=False)
    return ChartDrawn(ax, sl, nu, classes, mesh, hatched)


def chart_figure(ds: xr.Dataset, *, tol: float = STABILITY_TOL, **sel) -> tuple[Figure, ChartDrawn]:
    fig = Figure(figsize=(6.6, 5.6), layout="constrained")
    d = plot_stability_chart(ds, ax=fig.subplots(), tol=tol, **sel)
    _footer(fig, None, None, f"stable: max Re λ ≤ {tol:g}; oscillatory: |Im λ| > {IMAG_TOL:g}; "
            "dashed: band edge ν = |c2 − c1| (the paper's approximation holds for 0 < ν < |c2 − c1|)")
    return fig, d


# --------------------------------------------------------------------------- saving
def save_figure(fig: Figure, path, dpi: int = 130) -> Path:
    """Save as PNG or PDF (by suffix) without the metadata that changes between runs."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in (".png", ".pdf"):
        raise InputError(f"`--output` must end in .png or .pdf (got {path.name!r}).")
    path.parent.mkdir(parents=True, exist_ok=True)
    meta = {"Software": None} if suffix == ".png" else {"CreationDate": None, "ModDate": None, "Producer": None}
    fig.savefig(path, dpi=dpi, metadata=meta, bbox_inches="tight")
    return path
