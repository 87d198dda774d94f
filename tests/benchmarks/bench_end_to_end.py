"""End-to-end rate of ``sweep run`` (embedded LocalCluster, 2 workers, start-up included) against the paper's method.

    python tests/benchmarks/bench_end_to_end.py [--cells 50 200] [--omega-num 41 11] [--c1-num 8 4]
                                                [--baseline-points 12 3] [--spectra tridiagonal dense]
                                                [--h 0.05] [--c1-per-unit 1]

For each lattice size: one ``sweep run SPEC --workers 2 --no-progress`` subprocess per ``[solver] spectrum``
(a fresh store; the wall time from the launch of the CLI to its exit, so interpreter start-up, the cluster's
start-up, the scheduling and the zarr writes all count), on the Fig. 5 driven grid thinned to
``--omega-num`` omega x ``--c1-num`` c1 (c1 from 0.05 to 0.95, so the narrow-gap lines are in), Gamma = 0.04,
h = 0.05 (``--h -0.05 0.05``: both signs, as Fig. 5; the campaign then commits the units at -h as mirrors of
those at +h, docs/campaigns.md, and the script prints the ratio per atlas point and per computed point), both
branches, ``--c1-per-unit`` c1 values per unit (1; the Fig. 5 spec has 8), ``[verdict] factors = []`` (the
paper's method judges no point on larger lattices; the verdict's own cost is in ``bench_verdict.py``).

The baseline is the paper-style method of ``tests/benchmarks/bench_point.py``: ``scipy.optimize.fsolve`` on
the 2M real unknowns with its finite-difference Jacobian, warm-started along omega, then a dense ``eig`` of
the 2M x 2M linearization. It is timed in this process on ``--baseline-points`` omega points of one line
(c1 = 0.6, branch -1) and scaled to the grid's points with ideal 2-core parallelism (points x time per
point / 2): a lower bound on its cost. Prints points/s and the ratios, measured in one run; the load
average comes with them (the machine may be shared).

On a shared machine the wall-clock ratios depend on the load (two worker processes lose more to other users than
the one-process baseline), so the script also prints the **core-seconds** of each ``sweep run`` (user + system
CPU time of the CLI process and every process it waited for: the scheduler, the nannies, the workers; start-up
included) against the baseline's CPU time per point times the points: the ratio a quiet machine with ideal
2-core parallelism would show, start-up included.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

GAMMA, H = 0.04, 0.05


def spec(store: Path, cells: int, omega_num: int, c1_num: int, spectrum: str, hs: list[float] = (H,),
         c1_per_unit: int = 1) -> dict:
    return {
        "lattice": {"cells": cells},
        "grid": {"omega": {"start": -0.1, "stop": 0.6, "num": omega_num},
                 "c1": {"start": 0.05, "stop": 0.95, "num": c1_num},
                 "h": list(hs), "gamma": [GAMMA], "branch": "both"},
        "solver": {"spectrum": spectrum},
        "verdict": {"factors": []},  # the paper's method has no larger-lattice verdict (docs/verdict.md)
        "run": {"store": str(store), "c1_per_unit": min(c1_per_unit, c1_num)},
    }


def _children_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def sweep_run(work: Path, cells: int, omega_num: int, c1_num: int, spectrum: str, hs: list[float] = (H,),
              c1_per_unit: int = 1) -> tuple[float, int, float]:
    path = work / f"e2e-{cells}-{spectrum}.json"
    path.write_text(json.dumps(spec(work / f"e2e-{cells}-{spectrum}.zarr", cells, omega_num, c1_num, spectrum, hs,
                                    c1_per_unit)))
    env = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1",
               PYTHONWARNINGS="ignore")
    cpu0 = _children_cpu()
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-m", "sweep.cli", "run", str(path), "--workers", "2", "--no-progress",
                    "--dashboard", "none"], check=True, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    return wall, 2 * len(hs) * omega_num * c1_num, _children_cpu() - cpu0


def baseline_per_point(cells: int, points: int) -> tuple[float, float]:
    """Wall and CPU seconds per point of the paper-style method (fsolve + dense 2M x 2M eig), one line, warm-started."""
    from scipy.optimize import fsolve

    from workers import closed_forms as cf
    from workers.lattice import general_residual, linearization_dense, make_lattice
    from workers.states import solve_point

    c1, branch = 0.6, -1
    omega = np.linspace(branch * cf.chi(H, GAMMA) + 0.01, 0.37, points)
    lat = make_lattice(cells, c1)
    start = solve_point(float(omega[0]), c1, H, GAMMA, branch, cells=cells).psi
    x = np.ravel(np.column_stack([start.real, start.imag]))
    warnings.simplefilter("ignore", RuntimeWarning)  # fsolve's "not making good progress" near the band edge
    t0, c0 = time.perf_counter(), time.process_time()
    for w in omega:
        x = fsolve(general_residual, x, args=(lat, float(w), GAMMA, H), xtol=1e-12)
        np.linalg.eigvals(linearization_dense(x, lat, float(w), GAMMA, H))
    return (time.perf_counter() - t0) / points, (time.process_time() - c0) / points


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cells", type=int, nargs="+", default=[50, 200])
    ap.add_argument("--omega-num", type=int, nargs="+", default=[41, 11], help="per lattice size")
    ap.add_argument("--c1-num", type=int, nargs="+", default=[8, 4], help="per lattice size")
    ap.add_argument("--baseline-points", type=int, nargs="+", default=[12, 3], help="per lattice size")
    ap.add_argument("--spectra", nargs="+", default=["tridiagonal", "dense"])
    ap.add_argument("--h", type=float, nargs="+", default=[H], help="h values of the grid (-0.05 0.05: Fig. 5's)")
    ap.add_argument("--c1-per-unit", type=int, default=1)
    ap.add_argument("--workdir", default=None)
    args = ap.parse_args()
    # the units computed: a unit at -h whose partner at +h is in the grid is committed as its mirror
    computed = len({abs(h) for h in args.h}) / len(args.h)
    work = Path(args.workdir or tempfile.mkdtemp(prefix="bench-e2e-"))
    work.mkdir(parents=True, exist_ok=True)
    for k, cells in enumerate(args.cells):
        omega_num, c1_num, bpoints = args.omega_num[k], args.c1_num[k], args.baseline_points[k]
        base, base_cpu = baseline_per_point(cells, bpoints)
        rates, cpu_ratio = {}, {}
        for spectrum in args.spectra:
            wall, points, cpu = sweep_run(work, cells, omega_num, c1_num, spectrum, args.h, args.c1_per_unit)
            rates[spectrum] = points / wall
            cpu_ratio[spectrum] = points * base_cpu / cpu
            print(f"cells={cells:4d}: sweep run, spectrum = {spectrum!r}: {points} points in {wall:.1f} s "
                  f"(start-up included) = {points / wall:.1f} points/s; {cpu:.1f} core-seconds = "
                  f"{1e3 * cpu / points:.1f} ms/point; load {os.getloadavg()[0]:.1f}", flush=True)
        base_rate = 2.0 / base  # ideal 2-core parallelism
        print(f"cells={cells:4d}: paper-style baseline {1e3 * base:.0f} ms/point ({bpoints} points), "
              f"{base_rate:.2f} points/s on 2 cores (ideal); " +
              ", ".join(f"{s} {r / base_rate:.1f}x the baseline" for s, r in rates.items()) +
              (f"; tridiagonal / dense {rates['tridiagonal'] / rates['dense']:.2f}x"
               if {"tridiagonal", "dense"} <= rates.keys() else ""), flush=True)
        print(f"cells={cells:4d}: core-seconds: baseline {1e3 * base_cpu:.0f} ms CPU/point; " +
              ", ".join(f"{s} {r:.1f}x the baseline" for s, r in cpu_ratio.items()) +
              (f"; tridiagonal / dense {cpu_ratio['tridiagonal'] / cpu_ratio['dense']:.2f}x"
               if {"tridiagonal", "dense"} <= cpu_ratio.keys() else ""), flush=True)
        if computed < 1:
            print(f"cells={cells:4d}: per computed point (a {computed:.2f} share of the atlas's points: the units "
                  "at -h are mirrors): " + ", ".join(f"{s} {computed * r / base_rate:.1f}x (wall), "
                                               f"{computed * cpu_ratio[s]:.1f}x (core-s)" for s, r in rates.items()),
                  flush=True)
    print(f"load average at the end: {os.getloadavg()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
