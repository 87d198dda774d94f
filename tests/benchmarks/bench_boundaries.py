"""Benchmark: tracing every boundary of the Fig. 5 driven atlas, as a ratio to the time of the atlas itself.

    python tests/benchmarks/bench_boundaries.py                     # the Fig. 5 driven spec, 2 workers
    python tests/benchmarks/bench_boundaries.py --stride 2 --cells 25   # a reduced grid (every 2nd point)
    python tests/benchmarks/bench_boundaries.py --store ATLAS       # trace an existing atlas (fresh copy)
    python tests/benchmarks/bench_boundaries.py --store ATLAS --in-place   # ... and keep its traced groups

Runs the atlas on an embedded LocalCluster (one worker per core unless --workers), then traces its
boundaries on the same client (``sweep.runner.run_boundaries``), and prints

- wall ratio: tracing wall time / atlas wall time (same cluster);
- compute ratio: the sum of the panels' compute times / the sum of the units' compute times (what the
  tracing costs in CPU, independent of how the tasks were spread);
- CPU ratio: the tracing tasks' CPU seconds / the atlas units' CPU seconds (with ``--store``: estimated from
  ``--sample-units`` units recomputed here); the figure least disturbed by other load;
- spectra per point: the reduced spectra the tracing computed / the atlas's grid points (each atlas point
  is one spectrum and one continuation step).

With ``--store`` the atlas is not recomputed: its wall time is the sum of its recorded runs (the progress
file), and only the tracing is timed (on a copy, so the store is left as it was). Timings on a shared
machine are noisy; the ratios of one run are what to compare.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

for _k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):  # as the workers (sweep.runner.BLAS_ENV)
    os.environ.setdefault(_k, "1")

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))


def _sample_unit_cpu(spec, n: int) -> float:
    """The atlas's CPU seconds, estimated from ``n`` of its units recomputed in this process (spread over the plan)."""
    from sweep.plan import make_plan
    from workers.unit import compute_unit

    plan = make_plan(spec)
    units = list(plan.units())
    pick = [units[int(k)] for k in np.linspace(0, len(units) - 1, max(1, n))]
    cpu = 0.0
    for u in pick:
        t0 = time.thread_time()
        compute_unit(spec.axes["omega"], spec.axes["c1"][u.c1_start:u.c1_stop], u.h, u.gamma, u.branch,
                     cells=spec.lattice.cells, c2=spec.lattice.c2, boundary=spec.lattice.boundary,
                     method=spec.solver.method, tol=spec.solver.tol, max_iter=spec.solver.max_iter)
        cpu += time.thread_time() - t0
    return cpu / len(pick) * len(units)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--store", help="an existing complete atlas to trace (a copy of it)")
    ap.add_argument("--workers", type=int, default=None)
    ap.add_argument("--stride", type=int, default=1, help="keep every STRIDE-th omega and c1 (a reduced grid)")
    ap.add_argument("--in-place", action="store_true",
                    help="with --store: trace that store itself (its boundaries groups are kept), not a copy")
    ap.add_argument("--sample-units", type=int, default=3,
                    help="with --store: units recomputed here to estimate the atlas's CPU time (default 3)")
    ap.add_argument("--cells", type=int, default=None, help="lattice cells (default: the spec's 50)")
    args = ap.parse_args()

    from distributed import Client

    from sweep import paper
    from sweep import store as st_store
    from sweep.runner import make_local_cluster, run_boundaries, run_campaign

    tmp = Path(tempfile.mkdtemp(prefix="bench-boundaries-"))
    cluster = make_local_cluster(args.workers, dashboard_address=":0")
    client = Client(cluster)
    try:
        atlas = {}
        if args.store:
            store = Path(args.store) if args.in_place else tmp / "atlas.zarr"
            if not args.in_place:
                shutil.copytree(args.store, store, ignore=shutil.ignore_patterns("boundaries", "boundary_panels",
                                                                                 ".sweep-lock.json"))
            runs = st_store.read_progress(store).get("runs", [])
            atlas_wall = sum(float(r.get("seconds", 0.0)) for r in runs)
            atlas_compute = float("nan")
            spec = st_store.read_spec(store)
            n_points = int(spec.shape[0] * spec.shape[1] * spec.shape[2] * spec.shape[3] * spec.shape[4])
            atlas["source"] = f"existing store {args.store} (its recorded run time)"
            atlas_cpu = _sample_unit_cpu(spec, args.sample_units)
        else:
            spec = paper.builtin_spec("paper_fig5_driven")
            for axis in ("omega", "c1"):
                g = spec["grid"][axis]
                g["num"] = (g["num"] - 1) // args.stride + 1
            if args.cells:
                spec["lattice"]["cells"] = args.cells
            spec["run"]["store"] = os.fspath(tmp / "atlas.zarr")
            t0 = time.perf_counter()
            res = run_campaign(spec, client=client, progress=False, say=None)
            atlas_wall = time.perf_counter() - t0
            atlas_compute = res.compute_seconds
            atlas_cpu = res.cpu_seconds
            n_points = res.points_computed
            store = Path(res.store)
            atlas["source"] = (f"paper_fig5_driven, {spec['grid']['omega']['num']} omega x "
                               f"{spec['grid']['c1']['num']} c1, {spec['lattice']['cells']} cells")
        t0 = time.perf_counter()
        traced = run_boundaries(store, client=client, say=None, retrace=True)
        trace_wall = time.perf_counter() - t0
        table = st_store.open_boundaries(store)
        spectra = sum(s["evaluations"] for s in traced.summaries)
        out = {
            "atlas": atlas["source"],
            "threads": traced.threads,
            "atlas_points": n_points,
            "atlas_wall_seconds": round(atlas_wall, 2),
            "trace_wall_seconds": round(trace_wall, 2),
            "wall_ratio": round(trace_wall / atlas_wall, 4) if atlas_wall else None,
            "compute_ratio": (round(traced.compute_seconds / atlas_compute, 4)
                              if atlas_compute == atlas_compute and atlas_compute else None),
            "cpu_ratio": round(traced.cpu_seconds / atlas_cpu, 4) if atlas_cpu else None,
            "atlas_cpu_seconds": round(atlas_cpu, 2),
            "trace_cpu_seconds": round(traced.cpu_seconds, 2),
            "spectra_per_atlas_point": round(spectra / n_points, 4),
            "curves": int(table.sizes["curve"]) if table is not None else 0,
            "points_on_curves": int(table.sizes["point"]) if table is not None else 0,
        }
        print(json.dumps(out, indent=1))
    finally:
        client.close()
        cluster.close()
        shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
