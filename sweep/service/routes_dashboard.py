"""The dashboard of ``sweep serve`` at ``/ui``: plain HTML, JS and CSS shipped as package data, no build step.

Why this shape: the page is three static files (``sweep/service/static/``) and talks only to the JSON API
(same origin, ``Authorization: Bearer`` and ``Content-Type: application/json`` on every fetch; the token
is kept in ``sessionStorage``, never in a URL or a cookie). The heatmaps are SVG rectangles drawn from one
small JSON endpoint, ``GET /v1/campaigns/{id}/heatmap``, whose colours are computed on the server with the
colour map and norm of ``sweep plot`` (:func:`sweep.plots.make_norm`, ``RdBu_r``, the two greys), so the
page shows the same scale without re-implementing it, and a test can count cells and read their colours
and hover text from the DOM. Bokeh would have meant a second server protocol and a much larger page;
server-side PNGs could not be hovered or counted.
"""


import asyncio
import math
from importlib import resources
from pathlib import Path
from typing import Annotated, Any

from fastapi import FastAPI, Query
from fastapi.responses import HTMLResponse, RedirectResponse
from fastapi.staticfiles import StaticFiles

from workers import verdict as vd

__all__ = ["install", "heatmap_data", "VERDICTS"]

# the `verdict` variable's flags (when the atlas has it)
VERDICTS = {code: name for name, code in vd.FLAGS.items()}
FINITE_SIZE, UNRESOLVED = vd.FINITE_SIZE, vd.UNRESOLVED


def _num(x) -> float | None:
    x = float(x)
    return x if math.isfinite(x) else None


def heatmap_data(store: Path, tol: float | None = None) -> dict[str, Any]:
    """The heatmap panels of an atlas: every computed point of every (branch, Gamma, h) with its colour.

    The colours are those of :func:`sweep.plots.heatmap_figure`: one symlog norm centred at zero over
    every panel, ``RdBu_r`` for points with a state, light grey below onset, mid grey for any other
    status; points not computed yet are left out (not drawn).
    """
    import numpy as np
    from matplotlib import colormaps
    from matplotlib.colors import to_hex

    from sweep import open_atlas, plots
    from workers import status as st

    tol = plots.STABILITY_TOL if tol is None else tol
    ds = open_atlas(store).load()
    names = {v: k for k, v in st.FLAGS.items()}
    ok_all = ds.status.values == st.OK
    vals = np.where(ok_all, ds.max_re_lambda.values, np.nan)
    half = float(np.nanmax(np.abs(vals))) if np.isfinite(vals).any() else 0.0
    norm = plots.make_norm(half)
    cmap = colormaps[plots.CMAP]
    greys = {st.BELOW_ONSET: to_hex(plots.GREY_BELOW_ONSET)}
    grey_other = to_hex(plots.GREY_NOT_OK)
    has_verdict = "verdict" in ds.data_vars
    panels = []
    lat = plots._lattice_attrs(ds)
    for b in ds.branch.values:
        for g in ds.gamma.values:
            for hh in ds.h.values:
                sl = ds.sel(branch=b, gamma=g, h=hh).transpose("c1", "omega")
                status = sl.status.values
                ok = status == st.OK
                v = np.where(ok, sl.max_re_lambda.values, np.nan)
                stable = plots.stable_mask(v, float(g), float(hh), tol) & ok
                unstable = plots.unstable_mask(v, float(g), float(hh), tol) & ok
                deloc = ok & (sl.localization.values < plots.LOCALIZATION_THRESHOLD)
                verdict = sl.verdict.values if has_verdict else None
                cells = []
                for i, c1 in enumerate(sl.c1.values):
                    for j, w in enumerate(sl.omega.values):
                        s = int(status[i, j])
                        if s == st.NOT_COMPUTED:
                            continue
                        colour = to_hex(cmap(norm(v[i, j]))) if ok[i, j] else greys.get(s, grey_other)
                        # the marks of `sweep plot`: finite-size and unresolved instabilities from the verdict
                        # (mode_localization is a diagnostic only, PHYSICS.md section 5), delocalized states
                        judged = int(verdict[i, j]) if verdict is not None else None
                        marks = [name for name, code in (("finite_size", FINITE_SIZE), ("unresolved", UNRESOLVED))
                                 if judged == code] + (["delocalized"] if deloc[i, j] else [])
                        cells.append({"i": i, "j": j, "omega": float(w), "c1": float(c1), "status": names.get(s, s),
                                      "max_re_lambda": _num(sl.max_re_lambda.values[i, j]),
                                      "leading_imag": _num(sl.leading_imag.values[i, j]),
                                      "power": _num(sl.power.values[i, j]),
                                      "verdict": VERDICTS.get(judged, judged) if judged is not None else None,
                                      "stability": "stable" if stable[i, j] else "unstable" if unstable[i, j]
                                      else None, "colour": colour, "marks": marks})
                c1_line = np.linspace(sl.c1.values.min(), min(sl.c1.values.max(), lat["c2"]), 50)
                w_on, w_band = plots.existence_boundary(c1_line, c2=lat["c2"], h=float(hh), gamma=float(g),
                                                        branch=int(b))
                panels.append({"branch": int(b), "gamma": float(g), "h": float(hh),
                               "label": plots.panel_label(int(b), float(g), float(hh)),
                               "omega": [float(x) for x in sl.omega.values], "c1": [float(x) for x in sl.c1.values],
                               "cells": cells,
                               "existence": [[[_num(a), float(c)] for a, c in zip(w, c1_line)]
                                             for w in (w_on, w_band)]})
    ticks = sorted({0.0, half, -half, *([plots.SYMLOG_LINTHRESH, -plots.SYMLOG_LINTHRESH] if half else [])})
    scale = [{"value": t, "colour": to_hex(cmap(norm(t)))} for t in ticks]
    return {"tol": tol, "halfrange": half, "scale": scale, "has_verdict": has_verdict,
            "greys": {"below_onset": greys[st.BELOW_ONSET], "no_state": grey_other}, "panels": panels,
            "points_drawn": sum(len(p["cells"]) for p in panels)}


def _static(name: str) -> Path:
    return Path(str(resources.files("sweep.service") / "static" / name))


def install(app: FastAPI, prefix: str, user_dep, visible, problem, responses=lambda *codes: {}) -> None:
    """Mount the dashboard (``/ui``, ``/ui/static``, ``/`` redirects) and the heatmap endpoint on ``app``."""

    @app.get(f"{prefix}/campaigns/{{cid}}/heatmap", tags=["dashboard"],
             summary="the atlas as heatmap panels (colours of `sweep plot`) for the dashboard",
             responses=responses(404, 409))
    async def heatmap(cid: str, user: user_dep,
                      tol: Annotated[float | None, Query(gt=0, lt=1)] = None) -> dict[str, Any]:
        row = visible(cid, user)
        store = Path(row["store"])
        if not (store / "zarr.json").exists():
            raise problem(409, "No atlas yet", f"campaign {cid} has not created its atlas yet", kind="no-atlas")
        return await asyncio.to_thread(heatmap_data, store, tol)

    page = _static("index.html")

    @app.get("/ui", include_in_schema=False)
    async def ui() -> HTMLResponse:
        return HTMLResponse(page.read_text(), headers={"Cache-Control": "no-cache",
                                                       "Content-Security-Policy": "default-src 'self'; "
                                                       "img-src 'self' data:; frame-ancestors 'none'",
                                                       "X-Frame-Options": "DENY"})

    @app.get("/", include_in_schema=False)
    async def root() -> RedirectResponse:
        return RedirectResponse("/ui")

    app.mount("/ui/static", StaticFiles(directory=page.parent), name="ui-static")
