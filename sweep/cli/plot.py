"""``sweep plot`` (figures from an atlas or a simulation) and ``sweep paper`` (every figure of the paper).

    sweep plot atlas.zarr --kind heatmap --branch 1 --gamma 0.04 --h 0.05 -o fig5b.png
    sweep plot atlas.zarr --kind branches --gamma 0.04 --h 0.05 -o branches.pdf
    sweep plot atlas.zarr --kind power --branch -1 --gamma 0.04 --h -0.05 --c1 0.6 -o fig3c.png
    sweep plot atlas.zarr --kind chart -o chart.png                 # stability classes over (nu, c1)
    sweep plot atlas.zarr --kind state --omega 0.37 --c1 0.6 --branch 1 --gamma 0.04 --h 0.05 -o fig4b.png
    sweep plot run.nc -o fig6.png                                   # a `sweep simulate --out` dataset
    sweep plot atlas.zarr --kind validation --branch -1 --h 0.05 -o val.png   # `sweep validate`'s sample
    sweep paper OUTDIR [--quick] [--workers N | --scheduler ADDRESS]

A dimension of the atlas with a single value may be left out; a value that is not in the atlas exits with
code 2 and the allowed values.
"""

from __future__ import annotations

import os
from pathlib import Path

from sweep.errors import InputError
from sweep.validate import float_arg as _float
from sweep.validate import int_arg as _int

__all__ = ["register", "run_plot", "run_paper", "KINDS"]

KINDS = ("heatmap", "branches", "power", "chart", "state", "spacetime", "validation")


def register(subparsers) -> None:
    p = subparsers.add_parser("plot", help="figures from an atlas (heatmap, P(omega), state, chart) or a simulation",
                              description="Draw a figure from an atlas store (max Re lambda heatmap, both branches, "
                                          "P versus omega, stability chart, one state) or from a simulation "
                                          "dataset (space-time amplitude), to PNG or PDF.")
    p.add_argument("store", help="an atlas store (sweep run) or a simulation dataset (.nc/.zarr of sweep simulate)")
    p.add_argument("--kind", default=None, help=f"one of {', '.join(KINDS)} (default: heatmap for an atlas, "
                   "spacetime for a simulation)")
    p.add_argument("-o", "--output", required=True, help="FILE.png or FILE.pdf")
    p.add_argument("--branch", type=_int, default=None, help="branch s (1 or -1)")
    p.add_argument("--gamma", type=_float, default=None, help="Gamma")
    p.add_argument("--h", type=_float, default=None, help="h")
    p.add_argument("--c1", type=_float, default=None, help="c1 (power, state)")
    p.add_argument("--omega", type=_float, default=None, help="omega (state)")
    p.add_argument("--x", default="omega", help="heatmap abscissa: 'omega' (default) or 'nu' (nu_s = omega - s chi)")
    p.add_argument("--scale", default="symlog", help="heatmap colour scale: 'symlog' (default) or 'linear'")
    p.add_argument("--tol", type=_float, default=None, help="stability tolerance on max Re lambda (default 1e-6)")
    p.add_argument("--dpi", type=_int, default=130, help="resolution of a PNG (default 130)")
    p.set_defaults(func=run_plot)

    q = subparsers.add_parser("paper", help="regenerate every figure of the paper from the built-in specs",
                              description="Run the built-in specs (sweep/specs/paper_*.toml) through the campaign "
                                          "engine, the simulations, and draw every figure with an index.")
    q.add_argument("outdir", help="output directory (stores, specs, figures, index.md / index.html)")
    q.add_argument("--quick", action="store_true", help="the same specs at lower resolution (about a minute)")
    q.add_argument("--workers", type=_int, default=None, help="embedded LocalCluster of N workers (default: cores)")
    q.add_argument("--scheduler", default=None, help="address of an existing dask scheduler")
    q.add_argument("--no-progress", action="store_true", help="no progress output")
    q.set_defaults(func=run_paper)


def _open(path: str):
    import xarray as xr

    from sweep.storage import is_url

    if is_url(path):  # an atlas in object storage
        from sweep.store import open_dataset, store_path

        store_path(path)  # the fsspec package of the protocol is there
        try:
            return open_dataset(path)
        except Exception as exc:  # noqa: BLE001 - any reader failure is a bad input path here
            raise InputError(f"`store`: {path!r} is not an atlas ({type(exc).__name__})") from None
    p = Path(path)
    if not p.exists():
        raise InputError(f"`store`: no such file or directory: {path!r}")
    if p.suffix == ".nc":
        return xr.load_dataset(p)
    try:
        return xr.open_zarr(p, consolidated=None)
    except Exception as exc:  # noqa: BLE001 - any reader failure is a bad input path here
        raise InputError(f"`store`: {path!r} is not an atlas or a simulation dataset ({type(exc).__name__})") from None


def _boundaries(path: str):
    """The traced boundaries of an atlas (``sweep boundaries``), or None (then the grid contour is drawn)."""
    from sweep import store as st_store

    try:
        return st_store.open_boundaries(st_store.store_path(path))
    except Exception:  # noqa: BLE001 - not an atlas with boundaries: draw the grid contour
        return None


def make_plot(ds, kind: str | None, args) -> object:
    """The figure for ``sweep plot`` (a matplotlib Figure)."""
    from matplotlib.figure import Figure

    from sweep import plots

    tol = plots.STABILITY_TOL if args.tol is None else args.tol
    is_sim = "amplitude" in ds.data_vars
    kind = kind or ("spacetime" if is_sim else "heatmap")
    if kind not in KINDS:
        raise InputError(f"`--kind` must be one of {', '.join(KINDS)} (got {kind!r}).")
    if (kind == "spacetime") != is_sim:
        what = "a simulation dataset" if is_sim else "an atlas"
        raise InputError(f"`--kind` {kind} does not apply to {what} (STORE is {what}).")
    if args.x not in ("omega", "nu"):
        raise InputError(f"`--x` must be 'omega' or 'nu' (got {args.x!r}).")
    sel = dict(branch=args.branch, gamma=args.gamma, h=args.h)
    if kind == "spacetime":
        from sweep.plot_dynamics import plot_spacetime

        fig = Figure(figsize=(5.5, 4.4), layout="constrained")
        plot_spacetime(ds, ax=fig.subplots())
        return fig
    traced = _boundaries(args.store) if kind in ("heatmap", "branches") else None
    if kind == "heatmap":
        fig = Figure(figsize=(5.6, 5.0), layout="constrained")
        d = plots.plot_heatmap(ds, ax=fig.subplots(), x=args.x, scale=args.scale, tol=tol, boundaries=traced, **sel)
        if d.traced:
            d.ax.legend(handles=plots.boundary_legend_handles([d.traced]), loc="lower left", fontsize=6)
        plots._footer(fig, None, plots.SIGN_NOTE, "black lines: the traced stability boundaries (max Re λ = 0; "
                      "solid exponential, dash-dotted oscillatory)" if traced is not None else
                      f"black contour: stability boundary (max Re λ = {tol:g})")
        return fig
    if kind == "branches":
        branches = [int(b) for b in ds.branch.values]
        fig, _ = plots.heatmap_figure([(ds, dict(sel, branch=b)) for b in branches], tol=tol, x=args.x,
                                      scale=args.scale, boundaries=None if traced is None else [traced] * len(branches))
        return fig
    if kind == "validation":
        from sweep import store as st_store
        from sweep.plot_validation import validation_figure

        val = st_store.open_validation(st_store.store_path(args.store))
        if val is None:
            raise InputError(f"`store`: {args.store!r} has no validation (run `sweep validate {args.store}`)")
        fig, _ = validation_figure(ds, val, tol=tol, scale=args.scale, **sel)
        return fig
    if kind == "power":
        fig, _ = plots.power_figure([(ds, dict(sel, c1=args.c1))], tol=tol)
        return fig
    if kind == "chart":
        fig, _ = plots.chart_figure(ds, tol=tol, **sel)
        return fig
    # state: recompute one state with the atlas's lattice and solver, as `sweep point` does
    from sweep.plot_state import plot_state
    from workers.states import solve_point

    if args.omega is None or args.c1 is None:
        raise InputError("`--kind state` needs `--omega` and `--c1`.")
    sl = plots.select(ds, c1=args.c1, **sel)
    lat = plots._lattice_attrs(ds)
    state = solve_point(float(args.omega), float(sl.c1), float(sl.h), float(sl.gamma), int(sl.branch),
                        cells=lat["cells"], c2=lat["c2"], boundary=lat["boundary"])
    if state.psi is None:
        raise InputError(f"no edge state at omega = {args.omega:g}, c1 = {float(sl.c1):g}: status {state.status}.")
    fig = Figure(figsize=(12, 3.6), layout="constrained")
    plot_state(state, axes=fig.subplots(1, 3))
    return fig


def run_plot(args) -> int:
    from sweep import plots

    out = Path(args.output)
    if out.suffix.lower() not in (".png", ".pdf"):
        raise InputError(f"`--output` must end in .png or .pdf (got {args.output!r}).")
    ds = _open(args.store)
    fig = make_plot(ds, args.kind, args)
    plots.save_figure(fig, out, dpi=args.dpi)
    print(os.fspath(out))
    return 0


def run_paper(args) -> int:
    from sweep.paper import paper

    paper(args.outdir, quick=args.quick, workers=args.workers, scheduler=args.scheduler,
          progress=not args.no_progress)
    return 0
