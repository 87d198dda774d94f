"""Benchmark: the cost of adding one Gamma (or -h) value to an atlas, as a ratio to computing that slice alone.

    python tests/benchmarks/bench_extend.py [--omega 141] [--c1 91] [--c1-stride 1] [--cells 50] [--workers 2]
                                            [--factors 2,4 | --factors none]
                                            [--cases append,prepend,relayout,minus_h]

The defaults are the Fig. 5 atlas (141 omega x 91 c1, both branches, 50 cells, 8 c1 per unit). One embedded
LocalCluster (processes, 1 thread each, BLAS threads 1), warmed up, computes:

1. the base atlas at Gamma = 0.04 (not timed);
2. per case, the slice alone: the atlas of the added Gamma value only, into a fresh store (T_slice). It must be
   the same value: the cost of a slice depends on Gamma (at Gamma >= h = 0.05 there is no phase-locked state
   at all and a slice costs next to nothing);
3. the extension by Gamma = 0.045 (appended: every old unit is kept in place, nothing is copied), through
   ``run_campaign(extend=True)``, re-layout included (T_append);
4. the extension by Gamma = 0.02 (prepended: every old unit moves to a new chunk key and is copied), on a
   copy of the base atlas (T_prepend), and its re-layout alone (``sweep.extend.relayout``, T_relayout).

5. (case ``minus_h``) the extension by h = -0.05 of a copy of the base atlas (h = 0.05): every new unit is the
   mirror of a committed one and is copied from it, not computed (docs/campaigns.md, "h and -h"), against the
   slice h = -0.05 alone (computed: a fresh store has no mirror to copy).

Printed: T_append / T_slice, T_prepend / T_slice, T_relayout / T_slice and T_minus_h / T_slice (1.0 would mean
the extension costs what the slice does; the excess is the re-layout, the scan and the template of the grown
grid).
``--factors none`` leaves out the verdict's larger lattices (``[verdict] factors = []``: every unit cheaper, the
same for every case);
``--c1-stride 2`` takes every 2nd c1 value of the grid (Fig. 5: 46 of 91). The load average is printed before
and after: the ratios are of one run on one cluster, the absolute times are not comparable across loads. On a
machine whose load changes during the run the wall-time ratio moves with it; the units' compute CPU time (summed
over the units, ``CampaignResult.cpu_seconds``) is printed too, and its ratio does not.
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path


def spec(store: Path, n_omega: int, n_c1: int, cells: int, gamma: list[float], *, c1_stride: int = 1,
         factors: list[int] | None = None, h: float = 0.05) -> dict:
    import numpy as np

    c1 = np.linspace(0.05, 0.95, n_c1)[::c1_stride].tolist() if c1_stride > 1 else {"start": 0.05, "stop": 0.95,
                                                                                      "num": n_c1}
    n = len(c1) if isinstance(c1, list) else n_c1
    d = {"lattice": {"cells": cells},
         "grid": {"omega": {"start": -0.1, "stop": 0.6, "num": n_omega}, "c1": c1, "h": [h], "gamma": gamma,
                  "branch": "both"},
         "run": {"store": str(store), "c1_per_unit": min(8, n)}}
    if factors is not None:
        d["verdict"] = {"factors": factors}
    return d


APPEND, PREPEND = 0.045, 0.02  # both below h = 0.05: phase-locked states exist (chi = sqrt(h^2 - Gamma^2))


def _warm():
    import xarray  # noqa: F401
    import zarr  # noqa: F401

    import sweep.runner  # noqa: F401
    import workers.unit  # noqa: F401

    return os.getpid()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--omega", type=int, default=141)
    ap.add_argument("--c1", type=int, default=91)
    ap.add_argument("--cells", type=int, default=50)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--c1-stride", type=int, default=1, help="every Nth c1 value of the grid (default 1: all)")
    ap.add_argument("--factors", default=None, help="verdict.factors, comma-separated, or none (default: the "
                                                    "spec's default)")
    ap.add_argument("--cases", default="append,prepend,relayout,minus_h", help="which extensions to time")
    args = ap.parse_args()
    cases = set(args.cases.split(","))
    factors = None if args.factors is None else ([] if args.factors == "none" else
                                                 [int(f) for f in args.factors.split(",")])
    sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
    from distributed import Client

    from sweep import extend
    from sweep.runner import make_local_cluster, run_campaign

    tmp = Path(tempfile.mkdtemp(prefix="bench-extend-"))
    kw = {"progress": False, "say": None}
    try:
        with make_local_cluster(args.workers, dashboard_address=None) as cluster, Client(cluster) as client:
            client.run(_warm)
            grid = {"c1_stride": args.c1_stride, "factors": factors}
            load0 = os.getloadavg()
            base = tmp / "base.zarr"
            run_campaign(spec(base, args.omega, args.c1, args.cells, [0.04], **grid), client=client, **kw)
            prepend = tmp / "prepend.zarr"
            relayout_only = tmp / "relayout.zarr"
            minus_h = tmp / "minus_h.zarr"
            for case, path in (("prepend", prepend), ("relayout", relayout_only), ("minus_h", minus_h)):
                if case in cases:
                    shutil.copytree(base, path)

            slices: dict[float, tuple[float, int, float]] = {}

            def slice_alone(gamma: float) -> tuple[float, int]:
                if gamma not in slices:
                    t0 = time.perf_counter()
                    r = run_campaign(spec(tmp / f"slice-{gamma:g}.zarr", args.omega, args.c1, args.cells, [gamma],
                                          **grid), client=client, **kw)
                    slices[gamma] = (time.perf_counter() - t0, r.units_computed, r.cpu_seconds)
                return slices[gamma][:2]

            times = {}
            for case, gamma, path in (("append", APPEND, base), ("prepend", PREPEND, prepend)):
                if case not in cases:
                    continue
                t_slice, units = slice_alone(gamma)
                t0 = time.perf_counter()
                r = run_campaign(extend.check_extension(path, add={"gamma": [gamma]}), client=client, extend=True,
                                 **kw)
                times[case] = (time.perf_counter() - t0, gamma, r.cpu_seconds)
                assert r.units_computed == units and r.units_already_done == units, (r.units_computed, units)

            if "minus_h" in cases:
                t0 = time.perf_counter()
                r = run_campaign(spec(tmp / "slice-minus-h.zarr", args.omega, args.c1, args.cells, [0.04], h=-0.05,
                                      **grid), client=client, **kw)
                slices[-0.05] = (time.perf_counter() - t0, r.units_computed, r.cpu_seconds)
                t0 = time.perf_counter()
                r = run_campaign(extend.check_extension(minus_h, add={"h": [-0.05]}), client=client, extend=True, **kw)
                times["minus_h"] = (time.perf_counter() - t0, -0.05, r.cpu_seconds)
                assert r.units_computed == r.units_mirrored == slices[-0.05][1], (r.units_computed, r.units_mirrored)

            if "relayout" in cases:
                t_slice, units = slice_alone(PREPEND)
                grown = extend.check_extension(relayout_only, add={"gamma": [PREPEND]})
                t0 = time.perf_counter()
                entry = extend.relayout(relayout_only, grown)
                times["relayout"] = (time.perf_counter() - t0, PREPEND, float("nan"))
                assert entry["units_moved"] == units
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    n_c1 = len(range(0, args.c1, args.c1_stride))
    units = next(iter(slices.values()))[1]  # per slice: the same for every Gamma and h
    print(f"grid: {args.omega} omega x {n_c1} c1 (of {args.c1}, stride {args.c1_stride}) x 2 branches, {args.cells} "
          f"cells, verdict.factors {'default' if factors is None else factors}; {units} units per Gamma slice; "
          f"{args.workers} workers")
    for gamma, (t, _units, cpu) in slices.items():
        label = "h -0.05, Gamma 0.04" if gamma == -0.05 else f"Gamma {gamma:<6g}"
        print(f"slice alone, {label:<19s}{t:8.2f} s   (units' compute CPU {cpu:.1f} s)")
    what = {"append": "extend, Gamma appended: ", "prepend": "extend, Gamma prepended:",
            "relayout": "re-layout alone (prepend):", "minus_h": "extend, h = -0.05 added:"}
    notes = {"append": "(old units kept in place)", "prepend": "(every old unit copied)", "relayout": "",
             "minus_h": "(every new unit copied from its mirror at +h)"}
    for case, (t, gamma, cpu) in times.items():
        t_slice, _units, cpu_slice = slices[gamma]
        extra = "" if cpu != cpu else f"; units' compute CPU {cpu:.1f} s, ratio {cpu / cpu_slice:.3f}"
        of = "h = -0.05" if case == "minus_h" else f"Gamma {gamma:g}"
        print(f"{what[case]:27s}{t:8.2f} s   ratio {t / t_slice:.3f} to the slice of {of}{extra}  "
              f"{notes[case]}")
    load1 = os.getloadavg()
    print(f"load average before: {load0[0]:.1f} {load0[1]:.1f} {load0[2]:.1f}; after: {load1[0]:.1f} {load1[1]:.1f} "
          f"{load1[2]:.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
