"""``sweep run | resume | status | show | verify``: campaigns from the command line.

``status`` reads only zarr metadata and the status chunks (no dask, no xarray import), so it is quick
also on large atlases and while a run is writing.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import time
from pathlib import Path

from sweep.errors import InputError, SweepError
from sweep.validate import int_at_least

__all__ = ["register"]




def _cluster_options(p: argparse.ArgumentParser) -> None:
    g = p.add_mutually_exclusive_group()
    g.add_argument("--scheduler", metavar="ADDRESS", help="address of a running dask scheduler (tcp://host:port)")
    g.add_argument("--workers", type=int_at_least("--workers", 1), metavar="N",
                   help="worker processes of the embedded LocalCluster (default: one per core)")
    g.add_argument("--cluster", metavar="CONFIG",
                   help="start a cluster from a deploy config (e.g. deploy/slurm/cluster.yaml; dask-jobqueue)")
    p.add_argument("--tls-config", metavar="FILE",
                   help="dask TLS config for a tls:// --scheduler (the layout of deploy/tls/dask-tls.yaml)")
    p.add_argument("--break-lock", action="store_true",
                   help="replace a lock held by a run on another host (only if no run is active there)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--retry-failed", action="store_true", help="compute again the units marked failed")
    p.add_argument("--dashboard", default=":8787", metavar="ADDRESS",
                   help="dashboard address of the embedded cluster (default :8787; :0 for any free port; none)")


def register(subparsers) -> None:
    p = subparsers.add_parser("run", help="create or continue the atlas named in a spec")
    p.add_argument("spec", metavar="SPEC", help="campaign spec (.toml or .json)")
    _cluster_options(p)
    p.set_defaults(func=_run)

    p = subparsers.add_parser("resume", help="continue an atlas from the spec stored in it")
    p.add_argument("store", metavar="STORE")
    _cluster_options(p)
    p.set_defaults(func=_resume)

    p = subparsers.add_parser("status", help="done / pending / failed units and points, elapsed, rate")
    p.add_argument("store", metavar="STORE")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=_status)

    p = subparsers.add_parser("show", help="per (branch, gamma, h): fraction stable, largest growth rate")
    p.add_argument("store", metavar="STORE")
    p.add_argument("--tol", type=float, default=None,
                   help="stability tolerance on max Re lambda on the reference lattice "
                        "(default: the atlas's, 1e-6, with its verdict; another value ignores the verdict)")
    p.add_argument("--json", action="store_true", help="print JSON records")
    p.add_argument("--validation", action="store_true",
                   help="the confusion matrix of the atlas's validation in the chain (`sweep validate`)")
    p.set_defaults(func=_show)

    p = subparsers.add_parser("verify", help="check every committed unit's chunks; --repair uncommits bad units")
    p.add_argument("store", metavar="STORE")
    p.add_argument("--repair", action="store_true", help="uncommit units with bad chunks (resume recomputes them)")
    p.add_argument("--break-lock", action="store_true", help="with --repair: replace a lock of another host")
    p.set_defaults(func=_verify)


def _sigterm_to_interrupt() -> None:
    def handler(signum, frame):
        raise KeyboardInterrupt

    try:
        signal.signal(signal.SIGTERM, handler)
    except ValueError:  # not the main thread
        pass


def _campaign_kwargs(args) -> dict:
    """The run_campaign arguments; deploy and TLS configs are read and checked here (exit 2, nothing touched)."""
    from sweep import deploy

    if args.tls_config is not None and args.scheduler is None:
        raise InputError("`--tls-config` applies to `--scheduler tls://...` only")
    return {"workers": args.workers, "scheduler": args.scheduler, "progress": not args.no_progress,
            "retry_failed": args.retry_failed, "break_lock": args.break_lock,
            "cluster_config": None if args.cluster is None else deploy.load_cluster_config(args.cluster),
            "tls_config": None if args.tls_config is None else deploy.load_tls_config(args.tls_config),
            "dashboard_address": None if args.dashboard.lower() == "none" else args.dashboard}


def _exit_code(result) -> int:
    return 1 if result.units_failed else 0


def _run(args) -> int:
    from sweep.spec import load_spec

    spec = load_spec(args.spec)  # validate (exit 2) before anything is imported or touched
    from sweep.spec import check_size

    check_size(spec)
    from sweep.store import store_path

    store_path(spec.run.store)  # a URL whose fsspec package is missing: one line, before anything is touched
    kwargs = _campaign_kwargs(args)
    _sigterm_to_interrupt()
    from sweep.runner import run_campaign

    return _exit_code(run_campaign(spec, **kwargs))


def _existing_store(text: str) -> Path | str:
    """A local Path or a URL string of an existing atlas (InputError otherwise)."""
    from sweep.storage import location
    from sweep.store import store_path

    path = store_path(text)
    try:
        there = location(path).exists("zarr.json")
    except Exception as exc:  # e.g. no bucket, no credentials: say it in one line
        msg = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise InputError(f"`STORE`: cannot read {text!r}: {msg}") from None
    if not there:
        what = "an object prefix" if isinstance(path, str) else "a directory"
        raise InputError(f"`STORE`: no atlas at {text!r} (expected {what} with zarr.json)")
    from sweep.store import LOCK_NAME, read_attrs

    try:
        attrs = read_attrs(path)
    except SweepError as exc:
        raise InputError(f"`STORE`: {exc}") from None
    # a template being created by a run (locked) has no spec yet: the lock check that follows says so
    if "sweep_spec" not in attrs and not location(path).exists(LOCK_NAME):
        raise InputError(f"`STORE`: {text!r} is a zarr group but not a sweep atlas (no `sweep_spec` attribute)")
    return path


def _resume(args) -> int:
    path = _existing_store(args.store)
    kwargs = _campaign_kwargs(args)
    _sigterm_to_interrupt()
    from sweep.runner import resume_campaign

    return _exit_code(resume_campaign(path, **kwargs))


# ---------------------------------------------------------------- status
def status_report(path) -> dict:
    """Counts of units and points by state, the runs' elapsed time and rate (what ``sweep status`` prints)."""
    import numpy as np

    from sweep import store as st_store
    from sweep.plan import DONE, FAILED, PENDING, make_plan
    from workers import status as st

    spec = st_store.read_spec(path)
    plan = make_plan(spec)
    scan = st_store.scan(plan, path)
    nblocks, cpu, n_c1 = plan.unit_shape[3], plan.chunks[3], plan.shape[3]
    block = np.minimum(cpu, n_c1 - cpu * np.arange(nblocks)) * plan.shape[4]
    points_per_unit = np.broadcast_to(block, plan.unit_shape)
    progress = st_store.read_progress(path)
    runs = progress.get("runs", [])
    elapsed = sum(max(r.get("updated", 0) - r.get("started", 0), 0) for r in runs)
    last = runs[-1] if runs else {}
    last_seconds = max(last.get("updated", 0) - last.get("started", 0), 0) if last else 0
    owner = st_store.lock_owner(path)
    status_counts = {}
    if scan.status is not None:
        counts = np.bincount(scan.status.view(np.uint8).ravel(), minlength=256)
        names = {v: k for k, v in st.FLAGS.items()}
        status_counts = {names.get(int(v), str(int(v))): int(counts[v]) for v in np.flatnonzero(counts)}
    return {
        "store": os.fspath(path),
        "spec_hash": plan.hash,
        "shape": dict(zip(("branch", "gamma", "h", "c1", "omega"), plan.shape)),
        "units": {"total": plan.n_units, "done": scan.count(DONE), "failed": scan.count(FAILED),
                  "pending": scan.count(PENDING), "torn": len(scan.torn)},
        "points": {"total": plan.n_points, "done": int(points_per_unit[scan.states == DONE].sum()),
                   "failed": int(points_per_unit[scan.states == FAILED].sum()),
                   "pending": int(points_per_unit[scan.states == PENDING].sum())},
        "status_counts": status_counts,
        "running": owner,
        "runs": len(runs),
        "elapsed_seconds": round(elapsed, 1),
        "last_run": {"state": "running" if owner else last.get("state"), "points": last.get("points", 0),
                     "seconds": round(last_seconds, 1),
                     "points_per_second": round(last.get("points", 0) / last_seconds, 1) if last_seconds else None},
    }


def _status(args) -> int:
    path = _existing_store(args.store)
    rep = status_report(path)
    if args.json:
        print(json.dumps(rep))
        return 0
    u, p, last = rep["units"], rep["points"], rep["last_run"]
    print(f"store    {rep['store']}  (spec {rep['spec_hash'][:12]})")
    print("grid     " + " x ".join(f"{k} {v}" for k, v in rep["shape"].items()))
    print(f"units    {u['done']} done, {u['pending']} pending, {u['failed']} failed of {u['total']}"
          + (f" ({u['torn']} torn status chunks)" if u["torn"] else ""))
    print(f"points   {p['done']:,} done, {p['pending']:,} pending, {p['failed']:,} failed of {p['total']:,}")
    if rep["status_counts"]:
        print("statuses " + ", ".join(f"{k} {v:,}" for k, v in rep["status_counts"].items()))
    rate = f", {last['points_per_second']:,.0f} points/s" if last["points_per_second"] else ""
    if rep["runs"]:
        print(f"runs     {rep['runs']}, {rep['elapsed_seconds']:.0f} s elapsed; last: {last['state']}, "
              f"{last['points']:,} points in {last['seconds']:.0f} s{rate}")
    else:
        print("runs     none recorded")
    if rep["running"]:
        print(f"running  {rep['running']}")
    return 0


# ---------------------------------------------------------------- show
def _show(args) -> int:
    path = _existing_store(args.store)
    from sweep import queries
    from sweep.store import read_spec

    read_spec(path)  # a sweep atlas
    if getattr(args, "validation", False):
        from sweep.cli.validation import show_validation

        return show_validation(path, as_json=args.json)
    import sweep

    ds = sweep.open_atlas(path)
    rows = queries.summary_rows(ds, args.tol)
    tol = queries.atlas_tolerance(ds) if args.tol is None else args.tol
    if args.json:
        print(json.dumps({"tol": tol, "rows": rows}))
        return 0
    if args.tol is None and "verdict" in ds.data_vars:
        cells = ds.attrs.get("verdict_cells")
        print(f"stable: status ok and max Re lambda <= {tol:g}; an instability is judged on {cells} cells: "
              f"unstable (converges), finite-size (falls toward zero), unresolved")
    else:
        print(f"stable: status ok and max Re lambda <= {tol:g}")

    def count(v):
        return "-" if v is None else str(v)

    print(f"{'branch':>6} {'gamma':>8} {'h':>8} {'computed':>10} {'states':>8} {'stable':>7} {'unstable':>8} "
          f"{'finite-size':>11} {'unresolved':>10} {'max Re lambda':>14} {'at omega':>9} {'at c1':>7}")
    for r in rows:
        frac = "-" if r["stable_fraction"] is None else f"{r['stable_fraction']:.1%}"
        lam = "-" if r["max_re_lambda"] is None else f"{r['max_re_lambda']:.3e}"
        om = "-" if r["omega_at"] is None else f"{r['omega_at']:.4g}"
        c1 = "-" if r["c1_at"] is None else f"{r['c1_at']:.4g}"
        print(f"{r['branch']:>6} {r['gamma']:>8.4g} {r['h']:>8.4g} {r['computed']:>5}/{r['points']:<4} "
              f"{r['states']:>8} {frac:>7} {count(r['unstable']):>8} {count(r['finite_size']):>11} "
              f"{count(r['unresolved']):>10} {lam:>14} {om:>9} {c1:>7}")
    return 0



# ---------------------------------------------------------------- verify
def _verify(args) -> int:
    path = _existing_store(args.store)
    from sweep import store as st_store
    from sweep.plan import make_plan

    spec = st_store.read_spec(path)
    plan = make_plan(spec)
    t0 = time.perf_counter()
    problems = st_store.verify(plan, path)
    bad = {}
    for unit, what in problems:
        bad.setdefault(unit.index, (unit, []))[1].append(what)
    if not bad:
        print(f"ok: every committed unit of {os.fspath(path)} is sound ({time.perf_counter() - t0:.1f} s)")
        return 0
    for unit, whats in bad.values():
        print(f"unit {unit.name} (branch={unit.branch}, gamma={unit.gamma:g}, h={unit.h:g}, "
              f"c1[{unit.c1_start}:{unit.c1_stop}]): {'; '.join(whats)}")
    if not args.repair:
        print(f"{len(bad)} bad unit(s); `sweep verify --repair {os.fspath(path)}` uncommits them, "
              f"then `sweep resume` recomputes them", file=sys.stderr)
        return 1
    with st_store.StoreLock(path, break_lock=args.break_lock) as lock:
        if lock.notice:
            print(lock.notice, file=sys.stderr)
        st_store.remove_partials(path)
        for unit, _ in bad.values():
            st_store.uncommit(path, unit)
    print(f"uncommitted {len(bad)} unit(s); `sweep resume {os.fspath(path)}` recomputes them")
    return 0
