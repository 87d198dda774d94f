"""Benchmark: campaign throughput with 1 and 2 workers (target scaling >= 1.7x) and overhead (target <= 5 %).

    python tests/benchmarks/bench_campaign.py [--units 40] [--cells 30] [--per-unit 8]

For each worker count: a fresh embedded LocalCluster (processes, 1 thread each, BLAS threads 1), warmed
up (imports done on every worker), then one campaign into a fresh store. Printed per run: points/s and
overhead = (wall x workers - sum of the units' compute times) / sum of compute times, where wall runs from
the first submission to the last completion (scheduler, store writes, the tail of the last units and
the driver all count). Cluster start-up is not included.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
from pathlib import Path


def spec(store: Path, units: int, cells: int, per_unit: int) -> dict:
    return {
        "lattice": {"cells": cells},
        "grid": {"omega": {"start": -0.1, "stop": 0.6, "num": 141},
                 "c1": {"start": 0.1, "stop": 0.8, "num": per_unit * units // 2},
                 "h": [0.05], "gamma": [0.04], "branch": "both"},
        "run": {"store": str(store), "c1_per_unit": per_unit},
    }


def _warm():
    import xarray  # noqa: F401
    import zarr  # noqa: F401

    import sweep.runner  # noqa: F401
    import workers.unit  # noqa: F401

    return os.getpid()


def one(workers: int, work: Path, units: int, cells: int, per_unit: int):
    from distributed import Client

    from sweep.runner import make_local_cluster, run_campaign

    with make_local_cluster(workers, dashboard_address=None) as cluster, Client(cluster) as client:
        client.run(_warm)
        return run_campaign(spec(work / f"bench-{workers}.zarr", units, cells, per_unit), client=client, progress=False,
                            say=None)


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--units", type=int, default=40)
    ap.add_argument("--cells", type=int, default=30)
    ap.add_argument("--per-unit", type=int, default=8, help="c1 values per unit (x 141 omega)")
    ap.add_argument("--workdir", default=None)
    args = ap.parse_args()
    work = Path(args.workdir or tempfile.mkdtemp(prefix="bench-campaign-"))
    results = {}
    for n in (1, 2):
        r = one(n, work, args.units, args.cells, args.per_unit)
        results[n] = r
        print(f"{n} worker(s): {r.points_computed} points in {r.units_computed} units, wall {r.wall_seconds:.1f} s, "
              f"{r.points_per_second:.1f} points/s; compute {r.compute_seconds:.1f} s, writes {r.write_seconds:.2f} s; "
              f"overhead {r.overhead:.1%} (writes alone {r.write_seconds / r.compute_seconds:.1%}); "
              f"compute CPU {r.cpu_seconds:.1f} s = {r.cpu_seconds / r.compute_seconds:.0%} of compute wall "
              f"(below 100 %: the cores are shared with other processes)")
    for n, r in results.items():
        writes = sorted(u.write_seconds for u in r.units)
        print(f"{n} worker(s): unit writes median {1e3 * writes[len(writes) // 2]:.0f} ms, "
              f"max {1e3 * writes[-1]:.0f} ms; "
              f"unit compute median {sorted(u.compute_seconds for u in r.units)[len(r.units) // 2]:.2f} s")
    scaling = results[2].points_per_second / results[1].points_per_second
    print(f"scaling 2 vs 1 worker: {scaling:.2f}x (target >= 1.7x)")
    share = {n: r.cpu_seconds / r.compute_seconds for n, r in results.items()}
    cpu_scaling = scaling * share[1] / share[2]
    print(f"scaling corrected for the CPU share the workers got: {cpu_scaling:.2f}x")
    print(f"overhead with 2 workers: {results[2].overhead:.1%} of compute (target <= 5 %)")
    print(f"load average during the runs: {os.getloadavg()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
