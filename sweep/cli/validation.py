"""``sweep validate STORE``: check the atlas's verdicts against the full Klein–Gordon pendulum chain.

    sweep validate atlas.zarr --size 200 --seed 0 --eps 0.02 --eps 0.05      # sample, run, print the matrix
    sweep show --validation atlas.zarr [--json]                             # the confusion matrix again
    sweep plot atlas.zarr --kind validation --branch -1 --h 0.05 -o val.png  # the sample over the heatmap

The sample is stratified by (branch, verdict); every (sample point, eps) is one dask task on the campaign
engine, committed into the atlas's ``validation`` group, so a killed validation continues where it stopped
when run again with the same options (docs/validation.md).
"""

from __future__ import annotations

import json
import os
import sys

from sweep.validate import float_arg as _float
from sweep.validate import int_arg as _int
from sweep.validate import int_at_least

__all__ = ["register", "run_validate", "print_confusion", "show_validation"]


def register(subparsers) -> None:
    from sweep.validation import DEFAULTS

    p = subparsers.add_parser("validate", help="run a stratified sample of atlas points in the Klein-Gordon chain",
                              description="Sample atlas points stratified by verdict and branch, run each from the "
                                          "reduced state plus a small multiple of its leading eigenmode in the full "
                                          "Klein-Gordon pendulum chain (eq:nondim) at one or more eps, as dask tasks "
                                          "into the atlas's own store (group 'validation'), and print the confusion "
                                          "matrix reduced verdict x chain verdict per branch and eps.")
    p.add_argument("store", metavar="STORE", help="an atlas store with a verdict")
    p.add_argument("--size", type=_int, default=DEFAULTS["size"],
                   help=f"sample points (default {DEFAULTS['size']}), shared equally by the (branch, verdict) strata")
    p.add_argument("--seed", type=_int, default=DEFAULTS["seed"], help="seed of the sample (default 0)")
    p.add_argument("--eps", type=_float, action="append", default=None,
                   help="epsilon of the chain, repeatable (default 0.02)")
    p.add_argument("--T", type=_float, default=DEFAULTS["T"], dest="T",
                   help=f"slow time T = eps^2 t / 2 each run lasts at most (default {DEFAULTS['T']:g})")
    p.add_argument("--amplitude", type=_float, default=DEFAULTS["amplitude"],
                   help="perturbation along the leading eigenmode, relative to ||psi|| (default 1e-3)")
    p.add_argument("--series", type=_int, default=DEFAULTS["series"],
                   help="output times per run (default 201)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--scheduler", metavar="ADDRESS", help="address of a running dask scheduler")
    g.add_argument("--workers", type=int_at_least("--workers", 1), metavar="N",
                   help="worker processes of the embedded LocalCluster (default: one per core)")
    p.add_argument("--replace", action="store_true", help="replace a validation made with other options")
    p.add_argument("--retry-failed", action="store_true", help="run the units committed as failed again")
    p.add_argument("--json", action="store_true", help="print the confusion matrix as JSON")
    p.set_defaults(func=run_validate)


def run_validate(args) -> int:
    from sweep import store as st_store
    from sweep.runner import run_validation

    path = st_store.store_path(args.store)
    run_validation(path, size=args.size, seed=args.seed, eps=args.eps, T=args.T, amplitude=args.amplitude,
                   series=args.series, replace=args.replace, retry_failed=args.retry_failed, workers=args.workers,
                   scheduler=args.scheduler, say=lambda m: print(m, file=sys.stderr, flush=True))
    return show_validation(path, as_json=args.json)


def show_validation(path, *, as_json: bool = False) -> int:
    """Print the confusion matrix of an atlas's ``validation`` group (``sweep show --validation``)."""
    from sweep import store as st_store
    from sweep import validation as val
    from sweep.errors import InputError

    table = st_store.open_validation(path)
    if table is None:
        raise InputError(f"`store`: {os.fspath(path)!r} has no validation (run `sweep validate {os.fspath(path)}`)")
    rows = val.confusion_rows(table)
    if as_json:
        print(json.dumps({"store": os.fspath(path), "options": json.loads(table.attrs["options"]), "rows": rows}))
        return 0
    print_confusion(table, rows)
    return 0


def print_confusion(table, rows) -> None:
    import numpy as np

    from sweep import validation as val

    opts = json.loads(table.attrs["options"])
    wall = np.asarray(table["compute_seconds"].values)
    print(f"validation of {table.sizes['sample']} sample points (seed {opts['seed']}) in the Klein-Gordon chain, "
          f"each run to T = {opts['T']:g} (T = eps^2 t / 2) from psi + {opts['amplitude']:g} ||psi|| e; "
          f"task time {np.nansum(wall):.0f} s in all")
    chain = [c for c in val.CHAIN_NAMES.values()]
    for br in sorted({r["branch"] for r in rows}, reverse=True):
        for e in sorted({r["eps"] for r in rows}):
            sub = [r for r in rows if r["branch"] == br and r["eps"] == e and r["samples"]]
            if not sub:
                continue
            cols = [c for c in chain if any(r[c] for r in sub)]
            print(f"\nbranch {br:+d}, eps {e:g}: reduced verdict (rows) x chain verdict (columns)")
            print(f"{'':>12} " + " ".join(f"{c:>12}" for c in cols) + f" {'rate ratio':>11}")
            for r in sub:
                ratio = "-" if r["median_rate_ratio_grows"] is None else f"{r['median_rate_ratio_grows']:.4f}"
                print(f"{r['reduced']:>12} " + " ".join(f"{r[c]:>12}" for c in cols) + f" {ratio:>11}")
    print("\nrate ratio: median of chain_lambda / Re lambda over the points that grow in the chain "
          "(chain_lambda = 2 x fitted rate / eps^2)")
