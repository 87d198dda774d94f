"""Agreement of the structured spectrum path with the dense one on a set of omega lines.

    python tests/benchmarks/agree_spectrum.py [--cells 20 40 80] [--points 25] [--method tridiagonal]

Lines: both branches and the conservative case, c1 from deep in the topological phase to near the band
edge (c1 -> c2 makes the gap c2 - c1 small), omega over each branch's whole range (so across the stability
boundaries and up to the band edge). Prints the number of points compared, the largest
|difference of max Re lambda| (target 1e-9), the number of points whose leading eigenvalue changed type
(real / complex pair), and the fraction the chosen path (``--method``: "tridiagonal", the default, or
"structured") certified (the rest fell back to dense). A second set of points sits on the finer omega grid
``--near`` around the s = -1 stability boundary (c1 = 0.6, (Gamma, h) = (0.04, 0.05), omega ~ 0.3394).
Exits 1 when a difference is above 1e-9 or a type changed (the agreement docs/spectra.md states).
"""

from __future__ import annotations

import argparse
import os
import sys

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from workers import spectrum_structured as ss  # noqa: E402
from workers import spectrum_tridiagonal as tri  # noqa: E402
from workers import status as st  # noqa: E402
from workers.states import solve_line  # noqa: E402

CASES = [(0.0, 0.0, 1), (0.05, 0.04, 1), (0.05, 0.04, -1), (-0.05, 0.04, -1)]  # (h, Gamma, branch)
C1 = (0.3, 0.6, 0.85, 0.95)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--cells", type=int, nargs="+", default=[20, 40, 80])
    ap.add_argument("--points", type=int, default=25)
    ap.add_argument("--near", type=int, default=0, help="omega points around the s = -1 boundary, per lattice")
    ap.add_argument("--method", default="tridiagonal", choices=("tridiagonal", "structured"))
    ap.add_argument("--warm", action="store_true", help="tridiagonal: warm-start hopeless and skipped points")
    args = ap.parse_args()
    tri.WARM_START = args.warm
    n = worst = flips = 0
    for k in ss.STATS:
        ss.STATS[k] = 0
    for k in list(tri.STATS):
        tri.STATS[k] = 0
    lines = [(cells, h, gamma, branch, c1, np.linspace(-0.1, 1.0 - c1 + 0.1, args.points))
             for cells in args.cells for h, gamma, branch in CASES for c1 in C1]
    if args.near:
        lines += [(cells, 0.05, 0.04, -1, 0.6, np.linspace(0.335, 0.345, args.near)) for cells in args.cells]
    per_c1 = {}  # c1 -> [points tried by the tridiagonal path, fallbacks]
    for cells, h, gamma, branch, c1, omega in lines:
        p0, f0 = tri.STATS["points"], tri.STATS["fallback"]
        d = solve_line(omega, c1, h, gamma, branch, cells=cells, with_mode=False).arrays
        f = solve_line(omega, c1, h, gamma, branch, cells=cells, with_mode=False, spectrum=args.method).arrays
        ok = d["status"] == st.OK
        assert np.array_equal(ok, f["status"] == st.OK)
        n += int(ok.sum())
        diff = np.abs(d["max_re_lambda"][ok] - f["max_re_lambda"][ok])
        worst = max(worst, float(np.max(diff, initial=0.0)))
        flips += int(np.sum((d["leading_imag"][ok] > 1e-7) != (f["leading_imag"][ok] > 1e-7)))
        tot = per_c1.setdefault(c1, [0, 0])
        tot[0] += tri.STATS["points"] - p0
        tot[1] += tri.STATS["fallback"] - f0
    if args.method == "structured":
        cert = 1 - (ss.STATS["dense_start"] + ss.STATS["dense_fallback"]) / max(1, ss.STATS["points"])
    else:
        cert = 1 - tri.STATS["fallback"] / max(1, tri.STATS["points"])
        print("fallbacks by reason: " + ", ".join(f"{k} {v}" for k, v in tri.STATS.items() if k not in
                                                 ("points", "fallback")))
        print("fallbacks per c1: " + ", ".join(f"c1 = {c1}: {f} of {p}" for c1, (p, f) in sorted(per_c1.items())))
    print(f"{n} points at cells {args.cells}: max |d max Re lambda| {worst:.1e} (target 1e-9), "
          f"{flips} type changes, certified {100 * cert:.1f}% of points (the rest computed densely)")
    return 0 if worst <= 1e-9 and flips == 0 else 1  # the agreement docs/spectra.md states, or a failure


if __name__ == "__main__":
    sys.exit(main())
