"""Benchmark: the Klein–Gordon chain at the paper's eps = 0.02, cells = 50, T = 100 (t = 5e5).

    python tests/benchmarks/bench_kg.py            # about 1-2 minutes on one core
    python tests/benchmarks/bench_kg.py --full     # also runs DOP853 over the whole t = 5e5 (several minutes)

What it measures (printed, one line each):

1. the wall time of ``workers.dynamics_kg.integrate_kg`` (SABA_2 splitting compiled with numba, default
   step 0.25) over the full run, for the state of the paper's Fig. 6 (e, f) (c1 = 0.6, omega = 0.37,
   Gamma = 0.04, h = -0.05, branch -1) plus 1e-3 along its leading eigenmode; the compile time separately
   (numba caches the kernel on disk, so it is paid once per machine);
2. its accuracy: the complex envelope (reduced units) against ``scipy.integrate.solve_ivp`` DOP853 at
   rtol = 1e-12 on the first T_short = 2 (t = 1e4), and, over the full run, against itself at half and
   a quarter of the step (the error is O(dt^2), so these bracket it);
3. DOP853 on the same right-hand side (numpy, vectorized over sites) at the loosest rtol from a ladder
   that is at least as accurate as the splitting on [0, T_short]; its time on that span, extrapolated
   linearly to T = 100 (the work per unit time of a fixed-tolerance run does not change along the run),
   and, with ``--full``, measured over the whole run;
4. the speed ratio at matched accuracy, in wall time and in this process's CPU time (on a shared,
   loaded machine the CPU time is the fair measure; both are printed).

The error measure is max over output times and sites of |psi - psi_ref| / max |psi_ref|, psi the
demodulated envelope of ``workers.dynamics_kg.demodulate``. Both errors grow about linearly in t (phase
errors), so matching them on [0, T_short] matches the error per unit time; the printout shows the two
errors at T_short / 2 and T_short for that check.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from scipy.integrate import solve_ivp

from workers import dynamics_kg as kg
from workers.states import solve_point

EPS = 0.02
CELLS = 50
T_FULL = 100.0
T_SHORT = 2.0
CASE = dict(omega=0.37, c1=0.6, h=-0.05, gamma=0.04, branch=-1)
RTOLS = (1e-7, 1e-8, 1e-9, 1e-10, 1e-11)


def envelope_error(psi, ref) -> float:
    return float(np.max(np.abs(psi - ref)) / np.max(np.abs(ref)))


class Clock:
    """Wall time and this process's CPU time (the CPU time is what to compare on a loaded, shared machine)."""

    def __enter__(self):
        self.w0, self.c0 = time.perf_counter(), time.process_time()
        return self

    def __exit__(self, *exc):
        self.wall = time.perf_counter() - self.w0
        self.cpu = time.process_time() - self.c0

    def __str__(self):
        return f"{self.wall:.2f} s wall / {self.cpu:.2f} s CPU"


def run_splitting(u0, v0, params, t_end, samples, dt):
    with Clock() as clock:
        t, u, v, info = kg.integrate_kg(u0, v0, params, t_end, samples, dt=dt)
    return kg.demodulate(u, v, t, params), clock, info


def run_dop853(u0, v0, params, t_end, samples, rtol):
    m = u0.size

    def rhs(t, y):
        return np.concatenate([y[m:], kg.kg_force(y[:m], y[m:], t, params)])

    t_eval = np.linspace(0.0, t_end, samples)
    with Clock() as clock:
        sol = solve_ivp(rhs, (0.0, t_end), np.concatenate([u0, v0]), method="DOP853", rtol=rtol,
                        atol=rtol * 1e-3, t_eval=t_eval)
    if sol.status != 0:
        raise RuntimeError(sol.message)
    return kg.demodulate(sol.y[:m].T, sol.y[m:].T, t_eval, params), clock, sol.nfev


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--full", action="store_true", help="also run DOP853 over the full T = 100")
    ap.add_argument("--dt", type=float, default=kg.DEFAULT_DT, help="splitting step (default %(default)s)")
    args = ap.parse_args()

    state = solve_point(CASE["omega"], CASE["c1"], CASE["h"], CASE["gamma"], CASE["branch"], cells=CELLS)
    psi0 = state.psi + 1e-3 * state.mode_psi()
    params = kg.kg_parameters(state.lattice, EPS, CASE["omega"], CASE["gamma"], CASE["h"])
    u0, v0 = kg.initial_condition(psi0, EPS)
    t_full = 2 * T_FULL / EPS**2
    t_short = 2 * T_SHORT / EPS**2
    samples_full, samples_short = 401, 41  # output every T = 0.25 and 0.05
    print(f"KG chain eq:nondim, eps = {EPS}, cells = {CELLS} ({state.lattice.sites} sites), T = {T_FULL:g} "
          f"(t = {t_full:.3g}), case {CASE}, leading lambda = {state.spectrum.leading:.4g}")

    t0 = time.perf_counter()
    kg.integrate_kg(u0, v0, params, 10.0, 2, dt=args.dt)
    print(f"numba kernel load/compile (first call, cache=True): {time.perf_counter() - t0:.2f} s")

    # 1. the full run, and its self-convergence
    full, c_full, info = run_splitting(u0, v0, params, t_full, samples_full, args.dt)
    print(f"splitting SABA_{info['order']} dt = {info['dt']:.4g}, {info['steps']:.3g} steps, full run: {c_full}")
    half, _, _ = run_splitting(u0, v0, params, t_full, samples_full, args.dt / 2)
    quarter, _, _ = run_splitting(u0, v0, params, t_full, samples_full, args.dt / 4)
    e_half, e_quarter = envelope_error(full, quarter), envelope_error(half, quarter)
    print(f"  full-run envelope error (vs dt/4): dt {e_half:.2e}, dt/2 {e_quarter:.2e} "
          f"(ratio {e_half / e_quarter:.2f}; 5 for an O(dt^2) error, so the dt error is ~{e_half * 16 / 15:.2e})")

    # 2. independent reference on the short span
    ref, c_ref, nfev_ref = run_dop853(u0, v0, params, t_short, samples_short, 1e-12)
    print(f"reference DOP853 rtol 1e-12 on T <= {T_SHORT:g}: {c_ref}, {nfev_ref} evaluations")
    short, c_short, _ = run_splitting(u0, v0, params, t_short, samples_short, args.dt)
    mid = samples_short // 2
    e_split = envelope_error(short, ref)
    e_split_mid = envelope_error(short[: mid + 1], ref[: mid + 1])
    print(f"splitting on T <= {T_SHORT:g}: {c_short}, envelope error {e_split:.2e} "
          f"(at T <= {T_SHORT / 2:g}: {e_split_mid:.2e})")

    # 3. DOP853 at matched accuracy: the first rung at least as accurate, and the one before it
    rungs = []
    for rtol in RTOLS:
        psi, clock, nfev = run_dop853(u0, v0, params, t_short, samples_short, rtol)
        err = envelope_error(psi, ref)
        err_mid = envelope_error(psi[: mid + 1], ref[: mid + 1])
        print(f"DOP853 rtol {rtol:.0e} on T <= {T_SHORT:g}: {clock}, {nfev} evaluations, envelope error "
              f"{err:.2e} (at T <= {T_SHORT / 2:g}: {err_mid:.2e})")
        rungs.append((rtol, clock, err))
        if err <= e_split:
            break
    rtol, clock, err = rungs[-1]
    if err > e_split:
        print("no rtol in the ladder matched the splitting's accuracy")
        return
    scale = T_FULL / T_SHORT
    print(f"matched accuracy: DOP853 rtol {rtol:.0e} (error {err:.2e} <= splitting {e_split:.2e}), extrapolated "
          f"to T = {T_FULL:g}: {clock.wall * scale:.0f} s wall / {clock.cpu * scale:.0f} s CPU")
    print(f"SPEED RATIO vs the splitting's full run: {clock.wall * scale / c_full.wall:.0f}x wall, "
          f"{clock.cpu * scale / c_full.cpu:.0f}x CPU")
    if len(rungs) > 1:
        r0, c0, e0 = rungs[-2]
        # cost at exactly the splitting's error, interpolating log(CPU) in log(error) between the rungs
        x = (np.log(e_split) - np.log(e0)) / (np.log(err) - np.log(e0))
        cpu_match = float(np.exp(np.log(c0.cpu) + x * (np.log(clock.cpu) - np.log(c0.cpu))))
        print(f"  lower bound: DOP853 rtol {r0:.0e} (error {e0:.2e}, less accurate than the splitting) "
              f"extrapolated {c0.cpu * scale:.0f} s CPU: {c0.cpu * scale / c_full.cpu:.0f}x; interpolated to "
              f"the same error {e_split:.2e}: {cpu_match * scale:.0f} s CPU: {cpu_match * scale / c_full.cpu:.0f}x")
    if args.full:
        psi, c_dop, nfev = run_dop853(u0, v0, params, t_full, samples_full, rtol)
        print(f"DOP853 rtol {rtol:.0e} full run: {c_dop} ({nfev} evaluations), envelope difference to the "
              f"splitting at dt/4: {envelope_error(psi, quarter):.2e}; SPEED RATIO measured: "
              f"{c_dop.wall / c_full.wall:.0f}x wall, {c_dop.cpu / c_full.cpu:.0f}x CPU")


if __name__ == "__main__":
    main()
