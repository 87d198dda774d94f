"""Where the CPU time of a work unit goes: per-component CPU seconds of ``workers.unit.compute_unit``, in one process.

    python tests/benchmarks/profile_unit.py [--cells 200] [--omega-num 41] [--c1 0.05 0.564 0.821 0.95]
                                            [--spectrum tridiagonal] [--no-skip] [--warm] [--compare-warm]

Runs the units of the end-to-end benchmark's grid (``bench_end_to_end.py``: omega from -0.1 to 0.6, Gamma = 0.04,
h = 0.05, both branches, ``[verdict] factors = []``), one c1 per unit, after one warm-up unit (numba's cache and
the imports are loaded there, as in a worker's first task). The components are timed by wrapping them
(``time.thread_time``, so other users of the machine count less than in wall time): the O(M^2) attempt
(``sigma_candidate``: steps 1-3 of ``workers.spectrum_tridiagonal``; ``weierstrass_ba``: the certificate's
determinant sweeps), the dense fallbacks (``eigvals``), the continuation (``_arclength_newton``, ``_newton_at``,
``_tangent``), the leading eigenmode (``_inverse_iteration``). Prints CPU ms per unit and per point, the share of
each component and the tridiagonal path's counters (fallbacks, hopeless, skipped). ``--no-skip`` turns off the
skipping of hopeless runs (``HOPELESS_STREAK``) for a before/after in one process (``--compare`` runs both).
``--warm`` turns on the warm start of hopeless and skipped points (``WARM_START``); ``--compare-warm`` runs without,
then with it (both with the skipping), in this process.
"""

from __future__ import annotations

import argparse
import collections
import os
import sys
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

import workers.continuation as cont  # noqa: E402
import workers.spectrum_tridiagonal as tri  # noqa: E402
import workers.stability as stab  # noqa: E402
from workers.unit import compute_unit  # noqa: E402

GAMMA, H = 0.04, 0.05
CPU: dict[str, float] = collections.defaultdict(float)
CALLS: collections.Counter = collections.Counter()


def _wrap(owner, name: str, key: str | None = None) -> None:
    f = getattr(owner, name)
    key = key or name

    def timed(*a, **kw):
        t = time.thread_time()
        try:
            return f(*a, **kw)
        finally:
            CPU[key] += time.thread_time() - t
            CALLS[key] += 1

    setattr(owner, name, timed)


for _owner, _name in ((tri, "sigma_candidate"), (tri, "weierstrass_ba"), (tri, "candidate_growths"), (tri, "_pair"),
                      (tri, "certified_sigma"), (tri, "warm_sigma"), (tri, "predict_roots"),
                      (stab, "_inverse_iteration"), (stab.np.linalg, "eigvals"),
                      (cont.Continuation, "_newton_at"), (cont.Continuation, "_arclength_newton"),
                      (cont.Continuation, "_tangent")):
    _wrap(_owner, _name)


def run(cells: int, omega_num: int, c1_values, spectrum: str, skip: bool, warm: bool = False) -> None:
    omega = np.linspace(-0.1, 0.6, omega_num)
    saved, saved_warm = tri.HOPELESS_STREAK, tri.WARM_START
    tri.HOPELESS_STREAK = saved if skip else 10**9
    tri.WARM_START = warm
    # warm-up: points with a state, so that every kernel is loaded from numba's cache here
    compute_unit(np.linspace(0.1, 0.3, 3), [0.5], H, GAMMA, -1, cells=cells, spectrum=spectrum, verdict={"factors": []})
    CPU.clear()
    CALLS.clear()
    for k in tri.STATS:
        tri.STATS[k] = 0
    total, points = 0.0, 0
    for branch in (-1, 1):
        for c1 in c1_values:
            t0 = time.thread_time()
            compute_unit(omega, [float(c1)], H, GAMMA, branch, cells=cells, spectrum=spectrum, verdict={"factors": []})
            dt = time.thread_time() - t0
            total += dt
            points += omega.size
            print(f"cells={cells} {spectrum} branch {branch:+d} c1 {c1:.3f}: {1e3 * dt:7.0f} ms CPU, "
                  f"{1e3 * dt / omega.size:6.1f} ms/point", flush=True)
    tri.HOPELESS_STREAK, tri.WARM_START = saved, saved_warm
    print(f"cells={cells} {spectrum} (skip hopeless runs: {skip}, warm start: {warm}): {points} points, "
          f"{total:.2f} s CPU = {1e3 * total / points:.1f} ms/point; counters {dict(tri.STATS)}")
    for k in sorted(CPU, key=CPU.get, reverse=True):
        print(f"    {k:20s} {CPU[k]:7.2f} s CPU {100 * CPU[k] / total:5.1f} %  {CALLS[k]:6d} calls "
              f"{1e3 * CPU[k] / CALLS[k]:7.2f} ms/call")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cells", type=int, default=200)
    ap.add_argument("--omega-num", type=int, default=41)
    ap.add_argument("--c1", type=float, nargs="+", default=[0.05, 0.564, 0.821, 0.95])
    ap.add_argument("--spectrum", default="tridiagonal")
    ap.add_argument("--no-skip", action="store_true", help="do not skip the attempts in runs of hopeless points")
    ap.add_argument("--compare", action="store_true", help="without, then with the skipping, in this process")
    ap.add_argument("--warm", action="store_true", help="warm-start hopeless and skipped points (WARM_START)")
    ap.add_argument("--compare-warm", action="store_true", help="without, then with the warm start, in this process")
    args = ap.parse_args()
    if args.compare_warm:
        runs = [(not args.no_skip, False), (not args.no_skip, True)]
    else:
        runs = [(skip, args.warm) for skip in ((False, True) if args.compare else (not args.no_skip,))]
    for skip, warm in runs:
        run(args.cells, args.omega_num, args.c1, args.spectrum, skip, warm)
    print(f"load average: {os.getloadavg()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
