"""The validation sample drawn over the max Re lambda heatmap (``sweep plot --kind validation``).

One panel per eps of the ``validation`` group: the atlas's heatmap of one (branch, gamma, h) slice
(:func:`sweep.plots.plot_heatmap`) with the sample points of that slice on top, the marker saying the chain's
verdict (``workers.validation.CHAIN_FLAGS``): a filled circle where the state persists, an upward triangle where
the perturbation grows, a cross where the state is lost, a square where the run does not settle it, a small dot
where the unit is not computed (or failed, or had no state). The marker's edge is black where the chain agrees
with the reduced verdict (stable -> persists, any instability -> grows) and magenta where it does not.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from workers import validation as wv
from workers import verdict as vd

__all__ = ["MARKERS", "ValidationDrawn", "agrees", "validation_figure"]

MARKERS = {wv.PERSISTS: "o", wv.GROWS: "^", wv.LOST: "X", wv.UNRESOLVED: "s"}
OTHER_MARKER = "."
AGREE_EDGE, DISAGREE_EDGE = "k", "m"


@dataclass
class ValidationDrawn:
    """What :func:`validation_figure` drew: per eps, the (omega, c1) of the sample points and their verdicts."""

    figure: object
    eps: list[float]
    points: dict[float, dict[str, np.ndarray]] = field(default_factory=dict)  # eps -> omega, c1, chain, agree


def agrees(reduced: np.ndarray, chain: np.ndarray) -> np.ndarray:
    """True where the chain's verdict is the reduced one's: stable -> persists, an instability -> grows."""
    reduced, chain = np.asarray(reduced), np.asarray(chain)
    return ((reduced == vd.STABLE) & (chain == wv.PERSISTS)) | ((reduced != vd.STABLE) & (chain == wv.GROWS))


def validation_figure(ds, val, *, branch=None, gamma=None, h=None, tol: float = vd.STABILITY_TOL, scale="symlog"):
    """One heatmap per eps with the sample points of the (branch, gamma, h) slice; returns (Figure, ValidationDrawn)."""
    from matplotlib.figure import Figure
    from matplotlib.lines import Line2D

    from sweep import plots

    sl = plots.select(ds, branch=branch, gamma=gamma, h=h)
    b, g, hh = int(sl.branch), float(sl.gamma), float(sl.h)
    eps = [float(e) for e in val["eps"].values]
    fig = Figure(figsize=(5.4 * len(eps), 5.2), layout="constrained")
    axes = np.atleast_1d(fig.subplots(1, len(eps)))
    sel = ((np.asarray(val["branch"].values) == b) & np.isclose(val["gamma"].values, g)
           & np.isclose(val["h"].values, hh))
    drawn = ValidationDrawn(fig, eps)
    for j, (ax, e) in enumerate(zip(axes, eps)):
        plots.plot_heatmap(ds, branch=b, gamma=g, h=hh, ax=ax, tol=tol, scale=scale, legend=False,
                           title=f"{plots.panel_label(b, g, hh)}, chain at ε = {e:g}")
        om = np.asarray(val["omega"].values)[sel]
        c1 = np.asarray(val["c1"].values)[sel]
        chain = np.asarray(val["chain_verdict"].values[:, j])[sel]
        ok = agrees(np.asarray(val["reduced_verdict"].values)[sel], chain)
        for code in np.unique(chain):
            m = chain == code
            marker = MARKERS.get(int(code), OTHER_MARKER)
            ax.scatter(om[m], c1[m], marker=marker, s=28 if marker != OTHER_MARKER else 10, facecolor="0.95",
                       edgecolors=np.where(ok[m], AGREE_EDGE, DISAGREE_EDGE), linewidths=1.0, zorder=5)
        drawn.points[e] = {"omega": om, "c1": c1, "chain": chain, "agree": ok}
    handles = [Line2D([], [], ls="", marker=mk, mfc="0.95", mec="k", label=name)
               for name, mk in (("persists", "o"), ("grows", "^"), ("lost", "X"), ("unresolved", "s"))]
    handles += [Line2D([], [], ls="", marker="o", mfc="0.95", mec=DISAGREE_EDGE, label="disagrees with the atlas")]
    fig.legend(handles=handles, loc="outside lower center", ncol=5, fontsize=7, frameon=False)
    return fig, drawn
