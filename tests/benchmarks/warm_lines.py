"""The warm start of hopeless points on whole omega lines: how many it certifies, at what cost, agreement with dense.

    python tests/benchmarks/warm_lines.py [--cells 200] [--omega-num 41] [--c1 0.821 0.95]

Per line (omega from -0.1 to 0.6, Gamma = 0.04, h = 0.05, both branches: the narrow-gap lines of the end-to-end
benchmark's grid), the tridiagonal path without, then with ``workers.spectrum_tridiagonal.WARM_START`` (with the
skipping of hopeless runs both times), in this process, after one warm-up line: CPU seconds (``time.thread_time``)
of ``solve_line``, the counters (fallbacks, hopeless, skipped, warm-certified, warm starts refused), and max |max Re
lambda - dense| and the number of leading-type changes against the dense path on the same line. Exits 1 on a
difference above 1e-9 or a type change.

    python tests/benchmarks/warm_lines.py --probe [--cells 200] [--omega-num 141] [--c1 0.6]

``--probe`` asks instead whether a warm start would pay *before* the reduction (at every point, not only the
hopeless ones): on each line (tridiagonal path, no warm start), at every point with two previous spectra, it
times a warm start from the predicted roots (``predict_roots`` + ``warm_sigma``, the prediction also
alone) and the cold attempt
(``certified_sigma``) on the same matrix, and prints per line how many each certifies, their mean CPU per
attempt, and how far the predicted roots are from the certified ones (median and largest distance).
"""

from __future__ import annotations

import argparse
import os
import sys
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from workers import spectrum_tridiagonal as tri  # noqa: E402
from workers import status as st  # noqa: E402
from workers.states import solve_line  # noqa: E402

GAMMA, H = 0.04, 0.05


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cells", type=int, default=200)
    ap.add_argument("--omega-num", type=int, default=41)
    ap.add_argument("--c1", type=float, nargs="+", default=[0.821, 0.95])
    ap.add_argument("--probe", action="store_true", help="time a warm start before the reduction at every point")
    args = ap.parse_args()
    omega = np.linspace(-0.1, 0.6, args.omega_num)
    solve_line(np.linspace(0.1, 0.3, 3), 0.5, H, GAMMA, -1, cells=args.cells, with_mode=False, spectrum="tridiagonal")
    if args.probe:
        return probe(omega, args.c1, args.cells)
    worst, flips = 0.0, 0
    tot = {False: [0.0, 0], True: [0.0, 0]}
    for c1 in args.c1:
        for branch in (-1, 1):
            dense = solve_line(omega, c1, H, GAMMA, branch, cells=args.cells, with_mode=False).arrays
            ok = dense["status"] == st.OK
            for warm in (False, True):
                tri.WARM_START = warm
                for k in tri.STATS:
                    tri.STATS[k] = 0
                t0 = time.thread_time()
                fast = solve_line(omega, c1, H, GAMMA, branch, cells=args.cells, with_mode=False,
                                  spectrum="tridiagonal").arrays
                dt = time.thread_time() - t0
                tot[warm][0] += dt
                tot[warm][1] += omega.size
                diff = float(np.max(np.abs(fast["max_re_lambda"][ok] - dense["max_re_lambda"][ok]), initial=0.0))
                flip = int(np.sum((fast["leading_imag"][ok] > 1e-7) != (dense["leading_imag"][ok] > 1e-7)))
                worst, flips = max(worst, diff), flips + flip
                s = tri.STATS
                print(f"cells={args.cells} c1 {c1} branch {branch:+d} warm {warm!s:5}: {dt:6.2f} s CPU "
                      f"({1e3 * dt / omega.size:5.1f} ms/point); {s['points']} points, {s['fallback']} fallbacks "
                      f"({s['hopeless']} hopeless, {s['skipped']} skipped), {s['warm']} warm-certified, "
                      f"{s['warm_refused']} warm refused; max |d max Re lambda| {diff:.1e}, {flip} type changes",
                      flush=True)
    tri.WARM_START = False
    r = tot[False][0] / max(tot[True][0], 1e-12)
    print(f"all lines: {1e3 * tot[False][0] / tot[False][1]:.1f} ms/point without, "
          f"{1e3 * tot[True][0] / tot[True][1]:.1f} with the warm start (without / with = {r:.2f}); "
          f"max |d| {worst:.1e}, {flips} type changes; load average {os.getloadavg()}")
    return 0 if worst <= 1e-9 and flips == 0 else 1


def probe(omega: np.ndarray, c1s: list[float], cells: int) -> int:
    """The ``--probe`` runs (module docstring): warm start from the prediction against the cold attempt."""
    line_sigma = tri.line_sigma
    rows: list[tuple] = []

    def probing(a, b, kappa, bands, gamma, *, exact_zero, streak, nu=None, dense=None, warm=None):
        if streak is not None and nu is not None and len(streak.history) == 2:
            t0 = time.thread_time()
            start = tri.predict_roots(streak.history, nu)
            tp = time.thread_time()
            warm_s, _ = tri.warm_sigma(bands, gamma, start, exact_zero=exact_zero)
            t1 = time.thread_time()
            cold_s, _ = tri.certified_sigma(a, b, kappa, bands, gamma, exact_zero=exact_zero)
            t2 = time.thread_time()
            dist = np.nan
            if cold_s is not None:
                guess = np.concatenate([start[0], start[1], start[1].conj()])
                dist = np.abs(guess[:, None] - cold_s[None, :]).min(axis=1)
            rows.append((warm_s is not None, t1 - t0, cold_s is not None, t2 - t1, dist, tp - t0))
        return line_sigma(a, b, kappa, bands, gamma, exact_zero=exact_zero, streak=streak, nu=nu, dense=dense,
                          warm=False)

    tri.line_sigma = probing
    try:
        for c1 in c1s:
            for branch in (-1, 1):
                rows.clear()
                solve_line(omega, c1, H, GAMMA, branch, cells=cells, with_mode=False, spectrum="tridiagonal")
                if not rows:
                    print(f"cells={cells} c1 {c1} branch {branch:+d}: no point with two previous spectra")
                    continue
                warm_ok = sum(r[0] for r in rows)
                cold_ok = sum(r[2] for r in rows)
                dists = np.concatenate([r[4] for r in rows if r[2]]) if cold_ok else np.array([np.nan])
                print(f"cells={cells} c1 {c1} branch {branch:+d}: {len(rows)} points; warm start certified "
                      f"{warm_ok}, {1e3 * np.mean([r[1] for r in rows]):.1f} ms per attempt (the prediction "
                      f"{1e3 * np.mean([r[5] for r in rows]):.1f} ms of it); cold certified "
                      f"{cold_ok}, {1e3 * np.mean([r[3] for r in rows]):.1f} ms per attempt; predicted roots from "
                      f"the certified ones: median {np.median(dists):.1e}, largest {np.max(dists):.1e}", flush=True)
    finally:
        tri.line_sigma = line_sigma
    print(f"load average {os.getloadavg()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
