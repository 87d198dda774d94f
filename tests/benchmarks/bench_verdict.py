"""The cost of the verdict on the Fig. 5 driven atlas: the same units with and without the larger lattices.

    python tests/benchmarks/bench_verdict.py [--c1-stride 10] [--omega-num 141] [--cells 50]
                                             [--spectrum tridiagonal-warm]

The grid is the Fig. 5 driven one (``sweep/specs/paper_fig5_driven.toml``: 141 omega x 91 c1, Gamma = 0.04,
h = 0.05, both branches, 50 cells), thinned along c1 by ``--c1-stride`` (1 = the whole slice; every
stride-th c1 value keeps the mix of c1 the atlas has). Each c1 line is ``workers.unit.compute_unit`` with
``[verdict] factors = []`` (reference lattice only: every instability ``unresolved``) and with the default
factors (2N, 4N), in one process, one BLAS thread, alternating so that load changes hit both, with the
``[solver] spectrum`` of ``--spectrum`` (default: a spec's default, ``sweep.spec.DEFAULT_SPECTRUM``; with
"dense" the larger lattices use "tridiagonal", ``workers.verdict.VERDICT_SPECTRUM``). Prints both times (wall
and this process's CPU), their ratio, and the verdict counts. h = -0.05 is the same atlas (PHYSICS.md section 3)
and costs the same, so it is left out.
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from sweep.spec import DEFAULT_SPECTRUM  # noqa: E402
from workers import verdict as vd  # noqa: E402
from workers.unit import compute_unit  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--c1-stride", type=int, default=10)
    ap.add_argument("--omega-num", type=int, default=141)
    ap.add_argument("--cells", type=int, default=50)
    ap.add_argument("--spectrum", default=DEFAULT_SPECTRUM)
    args = ap.parse_args()
    omega = np.linspace(-0.1, 0.6, args.omega_num)
    c1_values = np.linspace(0.05, 0.95, 91)[:: args.c1_stride]
    times = {"reference only": 0.0, "with the verdict": 0.0}
    cpu = dict.fromkeys(times, 0.0)
    counts = np.zeros(6, dtype=int)
    extra = settled_2n = 0
    # untimed: the first calls load (or compile) the numba kernels of the larger lattices' spectrum path
    compute_unit(omega[::20], [0.65], 0.05, 0.04, 1, cells=args.cells, spectrum=args.spectrum,
                 verdict={"factors": vd.DEFAULT_CRITERION.factors})
    for branch in (1, -1):
        for c1 in c1_values:
            for name, factors in (("reference only", ()), ("with the verdict", vd.DEFAULT_CRITERION.factors)):
                t0, c0 = time.perf_counter(), time.process_time()
                out = compute_unit(omega, [c1], 0.05, 0.04, branch, cells=args.cells, spectrum=args.spectrum,
                                   verdict={"factors": factors})
                times[name] += time.perf_counter() - t0
                cpu[name] += time.process_time() - c0
                if factors:
                    counts += np.bincount(out["verdict"].ravel(), minlength=6)
                    extra += int((out["cells_large"] > 0).sum())
                    settled_2n += int((out["cells_large"] == 2 * args.cells).sum())
    points = 2 * c1_values.size * omega.size
    print(f"grid: {omega.size} omega x {c1_values.size} c1 (every {args.c1_stride}th of 91) x 2 branches = {points} "
          f"points, {args.cells} cells, Gamma = 0.04, h = 0.05, spectrum {args.spectrum!r}")
    for name, t in times.items():
        print(f"  {name:>17}: {t:8.1f} s ({cpu[name]:.1f} s CPU)")
    print(f"  ratio with / without the verdict: {times['with the verdict'] / times['reference only']:.2f} "
          f"({cpu['with the verdict'] / cpu['reference only']:.2f} in CPU)")
    print("  verdicts: " + ", ".join(f"{vd.NAMES[k]} {counts[k]}" for k in range(1, 6)))
    print(f"  points recomputed on larger lattices: {extra} of {points} ({extra / points:.0%}), "
          f"settled at 2N: {settled_2n}")


if __name__ == "__main__":
    main()
