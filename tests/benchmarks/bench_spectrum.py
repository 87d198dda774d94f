"""Per-point cost of the phase-locked spectrum: the tridiagonal (or structured) path against LAPACK's dense eigenvalues.

    python tests/benchmarks/bench_spectrum.py [--points 40] [--cells 50 100 200 400] [--method tridiagonal]
                                              [--c1 0.6] [--warm]

Along one omega line (c1 = 0.6, (Gamma, h) = (0.04, -0.05), branch -1, ``--points`` omega values over the
whole branch), at each lattice size: the time per point of ``np.linalg.eigvals`` of the M x M matrix B A,
of the ``--method`` path ("tridiagonal": workers.spectrum_tridiagonal; "structured": the simultaneous
iteration of workers.spectrum_structured, warm-started along the line; both dense where they cannot
certify, and that time is included), what fraction of its points it certified, and the largest
|difference of max Re lambda|; then the growth of both costs from the smallest to the largest lattice.
Then the leading-eigenmode cost (inverse iteration on the band, O(M)) against the former dense way
(dense B A, dense A y, dense solve). One run, as ratios (the machine may be shared). ``--c1`` picks another line
(0.95: the narrow gap, where the reductions are hopeless at 200 cells); ``--warm`` turns on the tridiagonal path's
warm start of hopeless points (``workers.spectrum_tridiagonal.WARM_START``).
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from workers import closed_forms as cf  # noqa: E402
from workers import spectrum_structured as ss  # noqa: E402
from workers import spectrum_tridiagonal as tri  # noqa: E402
from workers.lattice import dense_to_banded  # noqa: E402
from workers.stability import _ab_from_bands, _inverse_iteration, phase_locked_spectrum  # noqa: E402
from workers.states import solve_line  # noqa: E402

C1, H, GAMMA, BRANCH = 0.6, -0.05, 0.04, -1


def states(cells, points, c1=C1):
    chi = cf.chi(H, GAMMA)
    omega = np.linspace(BRANCH * chi + 0.005, 0.45, points)
    line = solve_line(omega, c1, H, GAMMA, BRANCH, cells=cells, keep_states=True, with_mode=False)
    z = np.conj(cf.zeta(H, GAMMA, BRANCH))
    return [(s.nu, (z * s.psi).real, s.lattice) for s in line.states if s.psi is not None], chi


def new_mode(phi, lat, nu, chi, sigma, leading):
    """The eigenmode as workers.stability computes it now: the band of B A, inverse iteration, banded A y."""
    a_diag = phi**2 - (nu + 2 * BRANCH * chi)
    bands = ss.ba_bands(a_diag, 3 * phi**2 - nu, lat.kappa)
    y = _inverse_iteration(_ab_from_bands(bands), (2, 2), sigma, lat.sites)
    return (lat.apply_k(y) + a_diag * y) / leading


def old_mode(phi, lat, nu, chi, sigma, leading):
    """The former eigenmode: dense B A, its band, inverse iteration, dense A y."""
    k = lat.k_dense()
    a = k + np.diag(phi**2 - (nu + 2 * BRANCH * chi))
    b = k + np.diag(3 * phi**2 - nu)
    ba = b @ a
    y = _inverse_iteration(dense_to_banded(ba, 2, 2), (2, 2), sigma, lat.sites)
    return (a @ y) / leading


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--points", type=int, default=40)
    ap.add_argument("--cells", type=int, nargs="+", default=[50, 100, 200, 400])
    ap.add_argument("--method", default="tridiagonal", choices=("tridiagonal", "structured"))
    ap.add_argument("--c1", type=float, default=C1)
    ap.add_argument("--warm", action="store_true", help="tridiagonal: warm-start hopeless points (WARM_START)")
    args = ap.parse_args()
    tri.WARM_START = args.warm
    ss._kernels()
    tri._kernel()
    per = {}
    for cells in args.cells:
        pts, chi = states(cells, args.points, args.c1)
        for nu, phi, lat in pts[:2]:  # untimed: numba's first calls (compilation or its disk cache) and LAPACK's
            phase_locked_spectrum(phi, lat, nu, chi, GAMMA, BRANCH, with_mode=False)
            phase_locked_spectrum(phi, lat, nu, chi, GAMMA, BRANCH, with_mode=False, method=args.method,
                                  tracker=ss.Tracker())
        t0 = time.perf_counter()
        dense = [phase_locked_spectrum(phi, lat, nu, chi, GAMMA, BRANCH, with_mode=False) for nu, phi, lat in pts]
        td = (time.perf_counter() - t0) / len(pts)
        for k in ss.STATS:
            ss.STATS[k] = 0
        for k in list(tri.STATS):
            tri.STATS[k] = 0
        tr = ss.Tracker()
        t0 = time.perf_counter()
        fast = [phase_locked_spectrum(phi, lat, nu, chi, GAMMA, BRANCH, with_mode=False, method=args.method,
                                      tracker=tr) for nu, phi, lat in pts]
        tf = (time.perf_counter() - t0) / len(pts)
        if args.method == "structured":
            cert = 1 - (ss.STATS["dense_start"] + ss.STATS["dense_fallback"]) / max(1, ss.STATS["points"])
        else:
            cert = 1 - tri.STATS["fallback"] / max(1, tri.STATS["points"])
        dr = max(abs(a.max_re_lambda - b.max_re_lambda) for a, b in zip(dense, fast))
        sigmas = [GAMMA * GAMMA - (s.eigenvalues[: s.eigenvalues.size // 2] + GAMMA) ** 2 for s in dense]
        counts = np.array([np.sum(sg.imag > 1e-12) for sg in sigmas])
        ncomplex = counts.mean()
        changed = np.mean(np.diff(counts) != 0)  # steps along the line where complex pairs appear or vanish
        sig0 = [complex(GAMMA * GAMMA - (s.leading + GAMMA) ** 2) for s in dense]
        tm = {}
        for name, f in (("new", new_mode), ("old", old_mode)):
            t0 = time.perf_counter()
            for (nu, phi, lat), sg, s in zip(pts, sig0, dense):
                f(phi, lat, nu, chi, sg, s.leading)
            tm[name] = (time.perf_counter() - t0) / len(pts)
        tm_new, tm_old = tm["new"], tm["old"]
        per[cells] = (td, tf)
        print(f"cells={cells:4d} (M={pts[0][2].sites}): dense eigvals {1e3 * td:8.2f} ms/point, {args.method} "
              f"{1e3 * tf:8.2f} ms/point, speed-up {td / tf:5.2f}x, certified {100 * cert:5.1f}% of points, "
              f"max |d max Re lambda| {dr:.1e}, complex pairs per point {ncomplex:.1f}, their number changes "
              f"between {100 * changed:.0f}% of consecutive points; "
              f"eigenmode {1e3 * tm_new:.3f} ms (was {1e3 * tm_old:.3f} ms, {tm_old / max(tm_new, 1e-9):.1f}x)")
        if args.method == "tridiagonal":
            print("           fallbacks by reason: " + ", ".join(f"{k} {v}" for k, v in tri.STATS.items()
                                                             if k not in ("points", "fallback") and v)
                  + f"; load {os.getloadavg()[0]:.1f}", flush=True)
    lo, hi = min(per), max(per)
    if lo != hi:
        print(f"growth {lo} -> {hi} cells: dense {per[hi][0] / per[lo][0]:.1f}x, {args.method} "
              f"{per[hi][1] / per[lo][1]:.1f}x (aim at most 16x)")


if __name__ == "__main__":
    main()
