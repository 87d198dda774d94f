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
import gzip
import json
import math
from importlib import resources
from pathlib import Path
from typing import Annotated, Any

import numpy as np
from fastapi import FastAPI, Query, Request, Response
from fastapi.responses import HTMLResponse, RedirectResponse
from fastapi.staticfiles import StaticFiles

from workers import verdict as vd

__all__ = ["install", "heatmap_data", "expand_cells", "grid_contour", "VERDICTS", "MARKS"]

# the `verdict` variable's flags (when the atlas has it)
VERDICTS = {code: name for name, code in vd.FLAGS.items()}
FINITE_SIZE, UNRESOLVED = vd.FINITE_SIZE, vd.UNRESOLVED


def _num(x) -> float | None:
    x = float(x)
    return x if math.isfinite(x) else None


MARKS = ("finite_size", "unresolved", "delocalized")  # bit i of a cell's `marks`
STABILITY = {0: None, 1: "stable", 2: "unstable"}


def _rounded(values) -> list[float | None]:
    """Numbers to 7 significant digits (the hover text shows 7), NaN and infinities as null."""
    return [float(f"{x:.7g}") if math.isfinite(x) else None for x in np.asarray(values, dtype=float).ravel().tolist()]


def grid_contour(xs, ys, stable, ok) -> list[list[list[float]]]:
    """The grid stability contour of ``sweep plot`` (``ax.contour`` of the stable mask at 0.5, masked where
    there is no state): contourpy's ``mpl2014`` generator, the one matplotlib uses, as [omega, c1] polylines."""
    import contourpy

    if not (stable.any() and (ok & ~stable).any()) or min(stable.shape) < 2:
        return []
    z = np.ma.masked_array(stable.astype(float), mask=~ok)
    gen = contourpy.contour_generator(np.asarray(xs, float), np.asarray(ys, float), z, name="mpl2014",
                                      corner_mask=True)
    out = []
    for pts, codes in zip(*gen.lines(0.5)):
        for part in np.split(pts, np.flatnonzero(codes == 1)[1:]):
            if len(part) > 1:
                out.append([[_num(a), _num(b)] for a, b in part.tolist()])
    return out


def boundary_styles() -> dict[str, dict[str, Any]]:
    """``sweep plot``'s line styles of the traced boundaries (:data:`sweep.plots.BOUNDARY_STYLES`) for SVG:
    colour, width and the dash pattern scaled by the width, as matplotlib scales it."""
    from matplotlib.colors import to_hex

    from sweep import plots

    out = {}
    for (kind, typ), style in plots.BOUNDARY_STYLES.items():
        lw = float(style.get("lw", 1.0))
        ls = style.get("ls", "-")
        dash = [round(d * lw, 3) for d in ls[1]] if isinstance(ls, tuple) else None
        out[f"{kind}/{typ}"] = {"stroke": to_hex(style.get("color", "k")), "width": lw, "dash": dash}
    return out


def heatmap_data(store: Path, tol: float | None = None, *, boundaries: bool = True) -> dict[str, Any]:
    """The heatmap panels of an atlas, compact: per panel, arrays over its cells (row-major in (c1, omega)).

    Per cell: ``status`` (the atlas's code; 0 = not computed, not drawn), ``colour`` (an index into the
    response's ``palette``, -1 when not drawn), ``max_re_lambda``, ``leading_imag`` and ``power`` to 7
    significant digits (null without a value), ``verdict`` (the code, -1 without a verdict variable),
    ``stability`` (0 none, 1 stable, 2 unstable: the masks of ``sweep plot``) and ``marks`` (a bit mask over
    ``marks``). The colours are those of :func:`sweep.plots.heatmap_figure`: one symlog norm centred at zero
    over every panel, ``RdBu_r`` for points with a state (one of the colour map's 256 entries), light grey
    below onset, mid grey for any other status. Each panel also carries the analytic existence lines, the
    traced boundaries of the atlas's ``boundaries`` table (:func:`routes_boundaries.panel_curves`) when it
    has one (and ``boundaries``), else the grid stability contour (as ``sweep plot`` draws one or the other).
    """
    from matplotlib import colormaps
    from matplotlib.colors import to_hex

    from sweep import open_atlas, plots
    from sweep import store as st_store
    from sweep.service.routes_boundaries import panel_curves
    from workers import status as st

    tol = plots.STABILITY_TOL if tol is None else tol
    ds = open_atlas(store).load()
    from sweep.boundaries import CURVE_VARIABLES, POINT_VARIABLES

    bnd = None
    if boundaries:  # False while the service traces this atlas (the group is being written)
        try:
            bnd = st_store.open_boundaries(store)
        except Exception:  # being written by a tracing outside the service: the next read has it
            bnd = None
        if bnd is not None and not set(POINT_VARIABLES + CURVE_VARIABLES) <= set(bnd.data_vars):
            bnd = None
    names = {int(v): k for k, v in st.FLAGS.items()}
    ok_all = ds.status.values == st.OK
    vals = np.where(ok_all, ds.max_re_lambda.values, np.nan)
    half = float(np.nanmax(np.abs(vals))) if np.isfinite(vals).any() else 0.0
    norm = plots.make_norm(half)
    cmap = colormaps[plots.CMAP]
    palette: list[str] = []
    index: dict[str, int] = {}

    def colour_index(hexes) -> np.ndarray:
        out = np.empty(len(hexes), dtype=np.int64)
        for k, hx in enumerate(hexes):
            if hx not in index:
                index[hx] = len(palette)
                palette.append(hx)
            out[k] = index[hx]
        return out

    grey_below, grey_other = to_hex(plots.GREY_BELOW_ONSET), to_hex(plots.GREY_NOT_OK)
    has_verdict = "verdict" in ds.data_vars
    panels = []
    lat = plots._lattice_attrs(ds)
    drawn_total = 0
    for b in ds.branch.values:
        for g in ds.gamma.values:
            for hh in ds.h.values:
                sl = ds.sel(branch=b, gamma=g, h=hh).transpose("c1", "omega")
                status = sl.status.values.astype(np.int64)
                ok = status == st.OK
                lam = sl.max_re_lambda.values
                v = np.where(ok, lam, np.nan)
                stable = plots.stable_mask(v, float(g), float(hh), tol) & ok
                unstable = plots.unstable_mask(v, float(g), float(hh), tol) & ok
                deloc = ok & (sl.localization.values < plots.LOCALIZATION_THRESHOLD)
                verdict = sl.verdict.values.astype(np.int64) if has_verdict else np.full(status.shape, -1)
                drawn = status != st.NOT_COMPUTED
                # the colours, vectorized as matplotlib's to_hex(cmap(norm(v))) rounds them
                rgb = np.round(cmap(norm(np.where(ok, v, 0.0)))[..., :3] * 255).astype(int)
                hexes = np.array([f"#{r:02x}{gg:02x}{bb:02x}" for r, gg, bb in rgb.reshape(-1, 3).tolist()])
                hexes = np.where(ok.ravel(), hexes, np.where(status.ravel() == st.BELOW_ONSET, grey_below,
                                                             grey_other))
                colour = np.where(drawn.ravel(), colour_index(hexes), -1)
                marks = ((verdict == FINITE_SIZE).astype(np.int64) | ((verdict == UNRESOLVED) << 1)
                         | (deloc << 2)) * drawn
                c1_line = np.linspace(sl.c1.values.min(), min(sl.c1.values.max(), lat["c2"]), 50)
                w_on, w_band = plots.existence_boundary(c1_line, c2=lat["c2"], h=float(hh), gamma=float(g),
                                                        branch=int(b))
                traced = panel_curves(bnd, branch=int(b), gamma=float(g), h=float(hh)) if bnd is not None else None
                n = int(drawn.sum())
                drawn_total += n
                panels.append({"branch": int(b), "gamma": float(g), "h": float(hh),
                               "label": plots.panel_label(int(b), float(g), float(hh)),
                               "omega": [float(x) for x in sl.omega.values], "c1": [float(x) for x in sl.c1.values],
                               "points_drawn": n,
                               "status": status.ravel().tolist(), "colour": colour.tolist(),
                               "max_re_lambda": _rounded(lam), "leading_imag": _rounded(sl.leading_imag.values),
                               "power": _rounded(sl.power.values), "verdict": verdict.ravel().tolist(),
                               "stability": np.where(stable, 1, np.where(unstable, 2, 0)).ravel().tolist(),
                               "marks": marks.ravel().tolist(),
                               "existence": [[[_num(a), float(c)] for a, c in zip(w, c1_line)]
                                             for w in (w_on, w_band)],
                               "boundaries": traced,
                               "contour": grid_contour(sl.omega.values, sl.c1.values, stable, ok)
                               if traced is None else []})
    ticks = sorted({0.0, half, -half, *([plots.SYMLOG_LINTHRESH, -plots.SYMLOG_LINTHRESH] if half else [])})
    scale = [{"value": t, "colour": to_hex(cmap(norm(t)))} for t in ticks]
    return {"format": 2, "tol": tol, "halfrange": half, "scale": scale, "has_verdict": has_verdict,
            "greys": {"below_onset": grey_below, "no_state": grey_other}, "palette": palette,
            "status_names": {str(k): v for k, v in names.items()},
            "verdict_names": {str(k): v for k, v in VERDICTS.items()}, "marks": list(MARKS),
            "stability_names": {str(k): v for k, v in STABILITY.items()},
            "traced": bnd is not None, "boundary_styles": boundary_styles(), "panels": panels,
            "points_drawn": drawn_total}


def expand_cells(data: dict[str, Any]) -> list[list[dict[str, Any]]]:
    """The compact panels as one dict per drawn cell (the JSON of format 1): for tests and the size benchmark."""
    out = []
    for p in data["panels"]:
        no = len(p["omega"])
        cells = []
        for k, s in enumerate(p["status"]):
            if s == 0:
                continue
            i, j = divmod(k, no)
            v = p["verdict"][k]
            cells.append({"i": i, "j": j, "omega": p["omega"][j], "c1": p["c1"][i],
                          "status": data["status_names"].get(str(s), s), "max_re_lambda": p["max_re_lambda"][k],
                          "leading_imag": p["leading_imag"][k], "power": p["power"][k],
                          "verdict": None if v < 0 else data["verdict_names"].get(str(v), v),
                          "stability": STABILITY[p["stability"][k]], "colour": data["palette"][p["colour"][k]],
                          "marks": [m for bit, m in enumerate(data["marks"]) if p["marks"][k] >> bit & 1]})
        out.append(cells)
    return out


def _heatmap_body(store: Path, tol: float | None, boundaries: bool = True) -> bytes:
    return json.dumps(heatmap_data(store, tol, boundaries=boundaries), allow_nan=False,
                      separators=(",", ":")).encode()


def _static(name: str) -> Path:
    return Path(str(resources.files("sweep.service") / "static" / name))


def install(app: FastAPI, prefix: str, user_dep, visible, problem, responses=lambda *codes: {}) -> None:
    """Mount the dashboard (``/ui``, ``/ui/static``, ``/`` redirects) and the heatmap endpoint on ``app``."""

    @app.get(f"{prefix}/campaigns/{{cid}}/heatmap", tags=["dashboard"],
             summary="the atlas as heatmap panels (colours of `sweep plot`) for the dashboard",
             responses=responses(404, 409))
    async def heatmap(cid: str, request: Request, user: user_dep,
                      tol: Annotated[float | None, Query(gt=0, lt=1)] = None) -> Response:
        row = visible(cid, user)
        store = Path(row["store"])
        if not (store / "zarr.json").exists():
            raise problem(409, "No atlas yet", f"campaign {cid} has not created its atlas yet", kind="no-atlas")
        # while the service traces this atlas its `boundaries` group is being written: not read until it is done
        tracing = row["spec_hash"] in getattr(getattr(request.app.state, "dispatcher", None), "tracing", ())
        body = await asyncio.to_thread(_heatmap_body, store, tol, not tracing)
        headers = {"Cache-Control": "private, no-cache", "Vary": "Accept-Encoding"}
        if "gzip" in request.headers.get("accept-encoding", "") and len(body) > 1024:
            body = await asyncio.to_thread(gzip.compress, body, 6)
            headers["Content-Encoding"] = "gzip"
        return Response(body, media_type="application/json", headers=headers)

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
