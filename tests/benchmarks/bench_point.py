"""Cost per grid point against a paper-style baseline, and the cost of one Newton step against cells.

    python tests/benchmarks/bench_point.py [--points 60] [--repeat 3]

Baseline (the paper's method, written here): ``scipy.optimize.fsolve`` on the complex stationary
system split into 2M real unknowns (finite-difference Jacobian, as MATLAB's fsolve by default),
warm-started from the previous omega, then a dense ``eig`` of the 2M x 2M linearization.
Ours: the phase-locked path (tridiagonal Newton along the continuation, M x M eigenproblem,
inverse iteration for the leading mode). Same points, same results (checked), one run, as ratios.
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402
from scipy.optimize import fsolve  # noqa: E402

from workers import closed_forms as cf  # noqa: E402
from workers.lattice import general_residual, linearization_dense, make_lattice  # noqa: E402
from workers.problems import PhaseLockedProblem  # noqa: E402
from workers.stability import phase_locked_spectrum  # noqa: E402
from workers.states import solve_line, solve_point  # noqa: E402

C1, H, GAMMA, BRANCH = 0.6, -0.05, 0.04, -1


def baseline(omega, cells):
    lat = make_lattice(cells, C1)
    start = solve_point(float(omega[0]), C1, H, GAMMA, BRANCH, cells=cells).psi
    x = np.ravel(np.column_stack([start.real, start.imag]))
    powers, maxre = [], []
    t0 = time.perf_counter()
    for w in omega:
        x = fsolve(general_residual, x, args=(lat, float(w), GAMMA, H), xtol=1e-12)
        lam = np.linalg.eigvals(linearization_dense(x, lat, float(w), GAMMA, H))
        powers.append(float(x @ x))
        maxre.append(float(lam.real.max()))
    return time.perf_counter() - t0, np.array(powers), np.array(maxre)


def ours(omega, cells):
    t0 = time.perf_counter()
    line = solve_line(omega, C1, H, GAMMA, BRANCH, cells=cells)
    return time.perf_counter() - t0, line.arrays["power"], line.arrays["max_re_lambda"]


def breakdown(omega, cells, repeat=3):
    """Where the time of our path goes, per point."""
    lat = make_lattice(cells, C1)
    chi = cf.chi(H, GAMMA)
    line = solve_line(omega, C1, H, GAMMA, BRANCH, cells=cells, keep_states=True)
    states = [(s.nu, (np.conj(cf.zeta(H, GAMMA, BRANCH)) * s.psi).real) for s in line.states]
    prob = PhaseLockedProblem(lat)
    from scipy.linalg import solve_banded

    def best(f):
        times = []
        for _ in range(repeat):
            t0 = time.perf_counter()
            for nu, phi in states:
                f(nu, phi)
            times.append(time.perf_counter() - t0)
        return min(times) / len(states)

    newton_step = best(lambda nu, phi: solve_banded((1, 1), prob.jacobian(phi, nu), prob.residual(phi, nu)))
    eig = best(lambda nu, phi: phase_locked_spectrum(phi, lat, nu, chi, GAMMA, BRANCH, with_mode=False))
    eig_mode = best(lambda nu, phi: phase_locked_spectrum(phi, lat, nu, chi, GAMMA, BRANCH, with_mode=True))
    k = lat.k_dense()
    only_eigvals = best(lambda nu, phi: np.linalg.eigvals((k + np.diag(3 * phi**2 - nu)) @ (k + np.diag(phi**2))))
    return dict(newton_step=newton_step, spectrum=eig, spectrum_and_mode=eig_mode, lapack_eigvals=only_eigvals)


def newton_step_scaling(cells_list=(50, 100, 200, 400, 800), repeat=2000):
    out = {}
    for cells in cells_list:
        lat = make_lattice(cells, C1)
        prob = PhaseLockedProblem(lat)
        phi = cf.onset_profile(0.1, lat.sites, C1, 1.0)
        from scipy.linalg import solve_banded

        times = []
        for _ in range(5):
            t0 = time.perf_counter()
            for _ in range(repeat):
                solve_banded((1, 1), prob.jacobian(phi, 0.1), prob.residual(phi, 0.1), overwrite_ab=True,
                             check_finite=False)
            times.append((time.perf_counter() - t0) / repeat)
        out[cells] = min(times)
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--points", type=int, default=60)
    args = ap.parse_args()
    chi = cf.chi(H, GAMMA)
    omega = np.linspace(BRANCH * chi + 0.01, 0.37, args.points)
    print(f"line: c1={C1}, (Gamma, h)=({GAMMA}, {H}), branch {BRANCH}, {args.points} omega points")
    for cells in (50, 100):
        tb, pb, rb = baseline(omega, cells)
        to, po, ro = ours(omega, cells)
        dp = np.max(np.abs(pb - po) / po)
        dr = np.max(np.abs(rb - ro))
        print(f"cells={cells:4d}: baseline {1e3 * tb / omega.size:8.2f} ms/point, ours {1e3 * to / omega.size:7.2f}"
              f" ms/point, speed-up {tb / to:6.1f}x   (max rel dP {dp:.1e}, max |d max Re lambda| {dr:.1e})")
        b = breakdown(omega, cells)
        total = to / omega.size
        print("             ours per point: " + ", ".join(f"{k} {1e3 * v:.3f} ms ({100 * v / total:.0f}%)"
                                                         for k, v in b.items()))
    sc = newton_step_scaling()
    base = sc[50]
    print("one Newton step (tridiagonal): " + ", ".join(f"{c} cells {1e6 * t:.1f} us ({t / base:.2f}x)"
                                                      for c, t in sc.items()))
    print(f"growth 50 -> 800 cells: {sc[800] / base:.2f}x (target at most 25x)")


if __name__ == "__main__":
    main()
