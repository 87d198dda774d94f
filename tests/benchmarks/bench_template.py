"""Benchmark: planning and writing the template of a 10^7-point spec (target 10 s), `sweep status` on it (2 s).

    python tests/benchmarks/bench_template.py [--workdir DIR]

Prints the times and their ratios to the targets (a ratio below 1 meets the target).
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

SPEC = {
    "lattice": {"cells": 50},
    "grid": {"omega": {"start": -0.1, "stop": 0.6, "num": 1000}, "c1": {"start": 0.05, "stop": 0.95, "num": 1000},
             "h": [0.05, 0.06, 0.07, 0.08, 0.09], "gamma": [0.04], "branch": "both"},
    "run": {"store": "big.zarr", "c1_per_unit": 8},
}


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--workdir", default=None)
    ap.add_argument("--committed", type=int, default=100, help="units to commit before timing `sweep status`")
    args = ap.parse_args()
    work = Path(args.workdir or tempfile.mkdtemp(prefix="bench-template-"))
    store = work / "big.zarr"
    spec_dict = dict(SPEC, run=dict(SPEC["run"], store=str(store)))

    t0 = time.perf_counter()
    from sweep.plan import make_plan, pending_units, unit_states
    from sweep.spec import check_size, parse_spec

    spec = parse_spec(spec_dict)
    est = check_size(spec)
    plan = make_plan(spec)
    import numpy as np

    pending = pending_units(plan, unit_states(plan, np.zeros(plan.shape, dtype=np.int8)))
    t_plan = time.perf_counter() - t0

    from sweep import store as st_store

    t1 = time.perf_counter()
    with st_store.StoreLock(store):
        st_store.create_or_open(spec, store, plan)
    t_template = time.perf_counter() - t1
    total = t_plan + t_template
    print(f"spec: {est}")
    print(f"plan ({len(pending)} units): {t_plan:.2f} s; template: {t_template:.2f} s; "
          f"together {total:.2f} s = {total / 10:.2f} x the 10 s target")

    with st_store.StoreLock(store) as lock:  # commit a few units (as failed: cheap) so that the scan reads chunks
        for unit in pending[: args.committed]:
            st_store.write_failed(store, unit, lock.run_id)
    times = []
    for _ in range(3):
        t2 = time.perf_counter()
        proc = subprocess.run([sys.executable, "-m", "sweep.cli", "status", str(store)], capture_output=True, text=True)
        times.append(time.perf_counter() - t2)
        assert proc.returncode == 0, proc.stderr
    print(proc.stdout.strip())
    best = min(times)
    print(f"`sweep status` ({args.committed} units committed): best {best:.2f} s of {len(times)} "
          f"(all: {', '.join(f'{t:.2f}' for t in times)}) = {best / 2:.2f} x the 2 s target")
    return 0


if __name__ == "__main__":
    sys.exit(main())
