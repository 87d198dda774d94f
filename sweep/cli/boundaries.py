"""``sweep boundaries STORE``: trace the atlas's stability and existence boundaries, show them, query them.

    sweep boundaries atlas.zarr                          # trace what is not traced yet, then a summary per panel
    sweep boundaries atlas.zarr --no-trace               # only the summary of what was traced
    sweep boundaries atlas.zarr --branch -1 --gamma 0.04 --h 0.05 --c1 0.6 --json     # omega where it changes
    sweep boundaries atlas.zarr --branch -1 --gamma 0.04 --h 0.05 --omega 0.3 --json  # the critical c1

The queries solve each crossing on the line itself (max Re lambda = 0, or the fold), bracketed by the
traced curves. A dimension with a single value may be left out.
"""

from __future__ import annotations

import json
import os

from sweep.errors import InputError
from sweep.validate import float_arg as _float
from sweep.validate import int_arg as _int
from sweep.validate import int_at_least

__all__ = ["register", "run_boundaries_cmd"]


def register(subparsers) -> None:
    p = subparsers.add_parser("boundaries", help="trace, show or query the stability and existence boundaries",
                              description="Trace every stability boundary (max Re lambda = 0, with its type) and "
                                          "existence boundary (folds) of an atlas to Newton tolerance, as dask tasks "
                                          "into the atlas's own store (group 'boundaries'); show them; or print where "
                                          "the class changes along one c1 (--c1) or one omega (--omega).")
    p.add_argument("store", metavar="STORE", help="an atlas store")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--scheduler", metavar="ADDRESS", help="address of a running dask scheduler")
    g.add_argument("--workers", type=int_at_least("--workers", 1), metavar="N",
                   help="worker processes of the embedded LocalCluster (default: one per core)")
    p.add_argument("--finite-size", action="store_true",
                   help="also trace the boundaries between finite_size and stable (they move with N)")
    p.add_argument("--refine", type=_int, default=1, help="chord-bisection passes along each curve (default 1)")
    p.add_argument("--retrace", action="store_true", help="trace every panel again")
    p.add_argument("--no-trace", action="store_true", help="do not trace: show (or query) what was traced")
    p.add_argument("--branch", type=_int, default=None, help="branch s (1 or -1), for --c1 / --omega")
    p.add_argument("--gamma", type=_float, default=None, help="Gamma, for --c1 / --omega")
    p.add_argument("--h", type=_float, default=None, help="h, for --c1 / --omega")
    q = p.add_mutually_exclusive_group()
    q.add_argument("--c1", type=_float, default=None, help="the omega values where the class changes along this c1")
    q.add_argument("--omega", type=_float, default=None, help="the c1 values where it changes along this omega")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=run_boundaries_cmd)


def run_boundaries_cmd(args) -> int:
    from sweep import boundaries as bnd
    from sweep import store as st_store
    from sweep.plots import select
    from sweep.runner import run_boundaries

    path = st_store.store_path(args.store)
    from sweep.storage import location

    if not location(path).exists("zarr.json"):
        raise InputError(f"`store`: no atlas at {args.store!r}")
    query = args.c1 is not None or args.omega is not None
    say = None if args.json else None
    if not args.no_trace and (not query or st_store.open_boundaries(path) is None):
        import sys

        run_boundaries(path, finite_size=args.finite_size, refine=args.refine, retrace=args.retrace,
                       workers=args.workers, scheduler=args.scheduler,
                       say=say or (lambda m: print(m, file=sys.stderr, flush=True)))
    table = st_store.open_boundaries(path)
    if table is None:
        raise InputError(f"`store`: {args.store!r} has no traced boundaries (run `sweep boundaries {args.store}`)")
    if not query:
        rows = bnd.summary_rows(table)
        if args.json:
            print(json.dumps({"store": os.fspath(path), "panels": rows}, indent=1))
        else:
            print(f"{'branch':>6} {'gamma':>7} {'h':>7} {'stab':>5} {'fsize':>5} {'exist':>5} {'points':>7} "
                  f"{'osc':>5} {'exp':>5} {'type chg':>8} {'band':>5}")
            for r in rows:
                print(f"{r['branch']:>6} {r['gamma']:>7g} {r['h']:>7g} {r['stability_curves']:>5} "
                      f"{r['finite_size_curves']:>5} {r['existence_curves']:>5} {r['points']:>7} "
                      f"{r['oscillatory_points']:>5} {r['exponential_points']:>5} {r['type_changes']:>8} "
                      f"{r['band_edge_points']:>5}")
        return 0
    ds = st_store.open_dataset(path)
    sl = select(ds, branch=args.branch, gamma=args.gamma, h=args.h)
    b, g, h = int(sl.branch), float(sl.gamma), float(sl.h)
    if args.c1 is not None and not (float(ds.c1.min()) <= args.c1 <= float(ds.c1.max())):
        raise InputError(f"`--c1` must lie in the atlas's c1 range [{float(ds.c1.min()):g}, {float(ds.c1.max()):g}]"
                         f" (got {args.c1:g}).")
    if args.omega is not None and not (float(ds.omega.min()) <= args.omega <= float(ds.omega.max())):
        raise InputError(f"`--omega` must lie in the atlas's omega range [{float(ds.omega.min()):g}, "
                         f"{float(ds.omega.max()):g}] (got {args.omega:g}).")
    rows = bnd.crossings(ds, table, branch=b, gamma=g, h=h, c1=args.c1, omega=args.omega)
    line = {"c1": args.c1} if args.c1 is not None else {"omega": args.omega}
    if args.json:
        print(json.dumps({"branch": b, "gamma": g, "h": h, **line, "crossings": rows}, indent=1))
    else:
        key = "omega" if args.c1 is not None else "c1"
        print(f"branch {b}, gamma {g:g}, h {h:g}, along {next(iter(line))} = {next(iter(line.values())):g}: "
              f"{len(rows)} crossing(s)")
        for r in rows:
            im = "" if r["imag_lambda"] is None else f"  |Im lambda| = {r['imag_lambda']:.6g}"
            print(f"  {key} = {r[key]:.10f}  {r['kind']:<11} {r['type']:<12}{im}")
    return 0
