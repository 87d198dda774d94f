"""Benchmark: the cost of adding one Gamma value to an atlas, as a ratio to computing that slice alone.

    python tests/benchmarks/bench_extend.py [--omega 141] [--c1 91] [--cells 50] [--workers 2]

The defaults are the Fig. 5 atlas (141 omega x 91 c1, both branches, 50 cells, 8 c1 per unit). One embedded
LocalCluster (processes, 1 thread each, BLAS threads 1), warmed up, computes:

1. the base atlas at Gamma = 0.04 (not timed);
2. the slice alone: the atlas of Gamma = 0.06 only, into a fresh store (time T_slice);
3. the extension by Gamma = 0.06 (appended: every old unit is kept in place, nothing is copied), through
   ``run_campaign(extend=True)``, re-layout included (T_append);
4. the extension by Gamma = 0.02 (prepended: every old unit moves to a new chunk key and is copied), on a
   copy of the base atlas (T_prepend), and its re-layout alone (``sweep.extend.relayout``, T_relayout).

Printed: T_append / T_slice, T_prepend / T_slice and T_relayout / T_slice (1.0 would mean the extension costs
what the slice does; the excess is the re-layout, the scan and the template of the grown grid).
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path


def spec(store: Path, n_omega: int, n_c1: int, cells: int, gamma: list[float]) -> dict:
    return {"lattice": {"cells": cells},
            "grid": {"omega": {"start": -0.1, "stop": 0.6, "num": n_omega},
                     "c1": {"start": 0.05, "stop": 0.95, "num": n_c1}, "h": [0.05], "gamma": gamma,
                     "branch": "both"},
            "run": {"store": str(store), "c1_per_unit": min(8, n_c1)}}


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
    args = ap.parse_args()
    sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
    from distributed import Client

    from sweep import extend
    from sweep.runner import make_local_cluster, run_campaign

    tmp = Path(tempfile.mkdtemp(prefix="bench-extend-"))
    kw = {"progress": False, "say": None}
    try:
        with make_local_cluster(args.workers, dashboard_address=None) as cluster, Client(cluster) as client:
            client.run(_warm)
            base = tmp / "base.zarr"
            run_campaign(spec(base, args.omega, args.c1, args.cells, [0.04]), client=client, **kw)
            prepend = tmp / "prepend.zarr"
            shutil.copytree(base, prepend)
            relayout_only = tmp / "relayout.zarr"
            shutil.copytree(base, relayout_only)

            t0 = time.perf_counter()
            r = run_campaign(spec(tmp / "slice.zarr", args.omega, args.c1, args.cells, [0.06]), client=client, **kw)
            t_slice = time.perf_counter() - t0
            units = r.units_computed

            t0 = time.perf_counter()
            r = run_campaign(extend.check_extension(base, add={"gamma": [0.06]}), client=client, extend=True, **kw)
            t_append = time.perf_counter() - t0
            assert r.units_computed == units and r.units_already_done == units, (r.units_computed, units)

            t0 = time.perf_counter()
            r = run_campaign(extend.check_extension(prepend, add={"gamma": [0.02]}), client=client, extend=True,
                             **kw)
            t_prepend = time.perf_counter() - t0
            assert r.units_computed == units and r.units_already_done == units

            grown = extend.check_extension(relayout_only, add={"gamma": [0.02]})
            t0 = time.perf_counter()
            entry = extend.relayout(relayout_only, grown)
            t_relayout = time.perf_counter() - t0
            assert entry["units_moved"] == units
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    print(f"grid: {args.omega} omega x {args.c1} c1 x 2 branches, {args.cells} cells; {units} units per Gamma slice; "
          f"{args.workers} workers")
    print(f"slice alone:              {t_slice:8.2f} s")
    print(f"extend, Gamma appended:   {t_append:8.2f} s   ratio {t_append / t_slice:.3f}  (old units kept in place)")
    print(f"extend, Gamma prepended:  {t_prepend:8.2f} s   ratio {t_prepend / t_slice:.3f}  (every old unit copied)")
    print(f"re-layout alone (prepend): {t_relayout:7.2f} s   ratio {t_relayout / t_slice:.3f}")
    print(f"load average: {os.getloadavg()[0]:.1f} {os.getloadavg()[1]:.1f} {os.getloadavg()[2]:.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
