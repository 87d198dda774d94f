"""One validation run: a reduced-model edge state, perturbed along its leading eigenmode, in the full chain.

The state psi_s at (omega, c1, h, Gamma, s) is the reduced model's (eq:stationary_system, continued from the
onset as ``sweep point`` does), with its leading eigenvalue lambda and eigenmode e (``EdgeState.mode_psi``,
unit norm). Two Klein–Gordon chains (eq:nondim, ``workers.dynamics_kg``) start from it: one from
psi_s + a ||psi_s|| e (a = ``amplitude``), one from psi_s itself (the reference). Their difference

    d(t) = || psi_perturbed(t) - psi_reference(t) ||_2        (envelopes demodulated at Omega / 2)

has no O(eps^2) floor (the chain's own stationary state is O(eps^2) away from psi_s; both runs share that
offset) and grows like exp(eps^2 Re(lambda) t / 2) while both runs stay near psi_s: the reduced model's slow
time is T = eps^2 t / 2 (PHYSICS.md section 6). The runs stop at the stated slow time ``T`` or as soon as
d > 0.1 ||psi_s|| (the perturbation is no longer small: the growth is resolved).

The criterion (``classify``; docs/validation.md), with G = max d / d(0) over the run and the trend
R = exp(mean log d over the last fifth of the run - mean log d over the first fifth):

- ``grows``: G >= GROWTH_FACTOR (e^3, three e-foldings): an instability of the state in the chain;
- ``persists``: R <= PERSIST_FACTOR (2), the perturbed chain's power within POWER_DRIFT (5 %) of the
  stationary power and its localization within LOCALIZATION_DROP (0.05) of it, for all of [0, T];
- ``lost``: no resolved growth, but the power or the localization left those bounds: the state does not
  persist in the chain although no exponential growth of the perturbation explains it;
- ``unresolved``: the perturbation grows by more than PERSIST_FACTOR but fewer than three e-foldings in T;
- ``no_state``: the reduced state (or its eigenmode) is not found.

The chain's growth rate is the least-squares slope of log d(t) over the linear window (from t = 0 until
d > FIT_CEILING ||psi_s|| or the reference run is more than max(FIT_CEILING ||psi_s||, 3 x its initial offset)
away from psi_s); ``chain_lambda`` = 2 slope / eps^2 is that rate in the reduced model's units, to compare with
Re lambda. The integration runs in segments of whole drive periods (the chain is periodic in t with period
2 pi / Omega, so restarting a segment at t = 0 is exact), so that an unstable run stops early.
"""

from __future__ import annotations

import math
import time

import numpy as np

__all__ = ["CHAIN_FLAGS", "NOT_COMPUTED", "PERSISTS", "GROWS", "LOST", "UNRESOLVED", "NO_STATE", "FAILED",
           "GROWTH_FACTOR", "PERSIST_FACTOR", "POWER_DRIFT", "LOCALIZATION_DROP", "STOP_CEILING", "FIT_CEILING",
           "RESULT_FIELDS", "classify", "fit_rate", "validate_point"]

NOT_COMPUTED, PERSISTS, GROWS, LOST, UNRESOLVED, NO_STATE, FAILED = 0, 1, 2, 3, 4, 5, 6
CHAIN_FLAGS = {"not_computed": NOT_COMPUTED, "persists": PERSISTS, "grows": GROWS, "lost": LOST,
               "unresolved": UNRESOLVED, "no_state": NO_STATE, "failed": FAILED}

GROWTH_FACTOR = math.exp(3.0)  # three e-foldings of the perturbation: a resolved growth
PERSIST_FACTOR = 2.0  # the perturbation's trend over the run at most doubles: it does not grow
POWER_DRIFT = 0.05  # relative drift of the perturbed chain's power from the stationary power
LOCALIZATION_DROP = 0.05  # drop of the fraction of the power on the first quarter of the lattice
STOP_CEILING = 0.1  # stop when d > 0.1 ||psi_s||: the perturbation is no longer small
FIT_CEILING = 0.01  # the linear window of the rate fit: d and the reference's offset below 1 % of ||psi_s||

# what validate_point returns, besides the perturbation series (name: long_name)
RESULT_FIELDS = {
    "chain_verdict": "the chain's verdict on the state (docs/validation.md)",
    "chain_rate": "fitted growth rate of the perturbation in the chain, per unit of chain time t",
    "chain_lambda": "the chain's growth rate in reduced units, 2 chain_rate / eps^2 (compare reduced_rate)",
    "predicted_rate": "eps^2 reduced_rate / 2: the reduced model's prediction of chain_rate",
    "rate_ratio": "chain_lambda / reduced_rate",
    "reduced_rate": "Re lambda of the leading eigenvalue, recomputed in the task (the reference lattice)",
    "reduced_imag": "Im lambda of the leading eigenvalue, recomputed in the task",
    "growth_factor": "max d / d(0) over the run (d: distance between the perturbed and the reference chain)",
    "trend_factor": "exp(mean log d over the last fifth of the run - mean log d over the first fifth)",
    "power_drift": "max |P(t) - P_s| / P_s of the perturbed chain over the run",
    "localization_drop": "max (localization_s - localization(t)) of the perturbed chain over the run",
    "reference_offset": "max ||psi_reference - psi_s|| / ||psi_s|| over the first tenth of the run (O(eps^2))",
    "fit_T_start": "slow time T where the rate fit starts",
    "fit_T_end": "slow time T where the rate fit ends",
    "T_run": "slow time T the chain was run to (less than T_end where it stopped early)",
    "t_run": "chain time t the chain was run to",
    "compute_seconds": "wall time of the task's computation",
    "cpu_seconds": "CPU time of the task's computation",
}


def fit_rate(t: np.ndarray, d: np.ndarray) -> float:
    """Least-squares slope of log d over the samples given (NaN if fewer than five usable ones)."""
    t = np.asarray(t, dtype=float)
    d = np.asarray(d, dtype=float)
    keep = np.isfinite(d) & (d > 0)
    if keep.sum() < 5:
        return float("nan")
    slope, _ = np.polyfit(t[keep], np.log(d[keep]), 1)
    return float(slope)


def classify(growth_factor: float, trend_factor: float, power_drift: float, localization_drop: float) -> int:
    """The chain's verdict from the run's figures (the order of the module docstring)."""
    if not math.isfinite(growth_factor) or growth_factor >= GROWTH_FACTOR:
        return GROWS
    kept = power_drift <= POWER_DRIFT and localization_drop <= LOCALIZATION_DROP
    if not kept:
        return LOST
    if trend_factor <= PERSIST_FACTOR:
        return PERSISTS
    return UNRESOLVED


def _empty(n_series: int) -> dict:
    out = {name: float("nan") for name in RESULT_FIELDS}
    out["chain_verdict"] = NO_STATE
    out["perturbation"] = np.full(n_series, np.nan)
    out["series_T"] = np.full(n_series, np.nan)
    return out


def validate_point(omega: float, c1: float, h: float, gamma: float, branch: int, *, eps: float, T: float,
                   amplitude: float = 1e-3, series: int = 201, segments: int = 20, cells: int = 50, c2: float = 1.0,
                   boundary: str = "paper", tol: float = 1e-10, max_iter: int = 30, dt: float | None = None) -> dict:
    """Run the reduced state at one point in the Klein–Gordon chain at ``eps`` up to slow time ``T``; judge it.

    Returns the fields of ``RESULT_FIELDS`` (floats; ``chain_verdict`` an int) and ``perturbation``,
    ``series_T``: d(t) / d(0) and the slow time at ``series`` equally spaced output times (NaN after an early
    stop). The output interval is a whole number of drive periods 2 pi / Omega, so T is rounded to that.
    """
    from workers import dynamics_kg as kg
    from workers import status as st
    from workers.states import solve_point

    wall0, cpu0 = time.perf_counter(), time.thread_time()
    out = _empty(series)
    state = solve_point(omega, c1, h, gamma, branch, cells=cells, c2=c2, boundary=boundary, method="phase-locked",
                        tol=tol, max_iter=max_iter)
    mode = state.mode_psi() if state.status == st.OK else None
    if mode is None or not np.all(np.isfinite(mode)):
        out.update(compute_seconds=time.perf_counter() - wall0, cpu_seconds=time.thread_time() - cpu0)
        return out
    lat = state.lattice
    psi_s = np.asarray(state.psi, dtype=complex)
    lam = complex(state.spectrum.leading)
    norm_s = float(np.linalg.norm(psi_s))
    power_s = norm_s**2
    q = lat.quarter
    loc_s = float(np.sum(np.abs(psi_s[:q]) ** 2) / power_s)
    d0 = amplitude * norm_s
    params = kg.kg_parameters(lat, eps, omega, gamma, h)
    period = 2.0 * math.pi / params.drive_frequency
    t_end = 2.0 * T / (eps * eps)
    per_sample = max(1, round(t_end / (series - 1) / period))  # drive periods per output interval
    tau = per_sample * period
    kw = {"dt": dt or kg.DEFAULT_DT, "order": kg.DEFAULT_ORDER}

    u, v = kg.initial_condition(psi_s + d0 * mode, eps)
    ur, vr = kg.initial_condition(psi_s, eps)
    t_all = np.arange(series) * tau
    d = np.full(series, np.nan)
    ref = np.full(series, np.nan)
    pw = np.full(series, np.nan)
    loc = np.full(series, np.nan)

    def record(k0: int, uu, vv, uur, vvr):
        t = t_all[k0:k0 + len(uu)]
        psi = kg.demodulate(uu, vv, t, params)
        psi_r = kg.demodulate(uur, vvr, t, params)
        a2 = np.abs(psi) ** 2
        d[k0:k0 + len(uu)] = np.linalg.norm(psi - psi_r, axis=1)
        ref[k0:k0 + len(uu)] = np.linalg.norm(psi_r - psi_s, axis=1)
        pw[k0:k0 + len(uu)] = a2.sum(axis=1)
        loc[k0:k0 + len(uu)] = a2[:, :q].sum(axis=1) / a2.sum(axis=1)

    record(0, u[None], v[None], ur[None], vr[None])
    d0_measured = d[0]
    done = 0
    per_segment = max(1, -(-(series - 1) // max(1, segments)))
    while done < series - 1:
        n = min(per_segment, series - 1 - done)
        # the chain is periodic in t with the drive period; each segment restarts at t = 0 exactly
        _, us, vs, _ = kg.integrate_kg(u, v, params, n * tau, n + 1, **kw)
        _, urs, vrs, _ = kg.integrate_kg(ur, vr, params, n * tau, n + 1, **kw)
        record(done + 1, us[1:], vs[1:], urs[1:], vrs[1:])
        u, v, ur, vr = us[-1], vs[-1], urs[-1], vrs[-1]
        done += n
        seg = d[done - n + 1: done + 1]
        if not np.all(np.isfinite(seg)) or np.nanmax(seg) > STOP_CEILING * norm_s:
            break
    last = done  # index of the last sample computed
    tt = t_all[: last + 1]
    dd = d[: last + 1]
    rr = ref[: last + 1]
    early = rr[: max(2, (last + 1) // 10)]
    ref_offset = float(np.nanmax(early)) / norm_s
    ref_limit = max(FIT_CEILING * norm_s, 3.0 * float(np.nanmax(early)))
    over = np.flatnonzero(~np.isfinite(dd) | (dd > FIT_CEILING * norm_s) | ~np.isfinite(rr) | (rr > ref_limit))
    window = slice(0, over[0] if over.size else last + 1)
    rate = fit_rate(tt[window], dd[window])
    growth = float(np.nanmax(dd) / d0_measured) if np.all(np.isfinite(dd)) else float("inf")
    fifth = max(1, (last + 1) // 5)
    with np.errstate(divide="ignore", invalid="ignore"):
        logd = np.log(dd)
    trend = float(np.exp(np.nanmean(logd[-fifth:]) - np.nanmean(logd[:fifth])))
    drift = float(np.nanmax(np.abs(pw[: last + 1] - power_s)) / power_s)
    drop = float(np.nanmax(loc_s - loc[: last + 1]))
    wt = tt[window]
    out.update(
        chain_verdict=classify(growth, trend, drift, drop),
        chain_rate=rate, chain_lambda=2.0 * rate / (eps * eps), predicted_rate=0.5 * eps * eps * lam.real,
        rate_ratio=(2.0 * rate / (eps * eps)) / lam.real if lam.real != 0 else float("nan"),
        reduced_rate=lam.real, reduced_imag=lam.imag, growth_factor=growth, trend_factor=trend, power_drift=drift,
        localization_drop=drop, reference_offset=ref_offset,
        fit_T_start=0.5 * eps * eps * float(wt[0]) if wt.size else float("nan"),
        fit_T_end=0.5 * eps * eps * float(wt[-1]) if wt.size else float("nan"),
        T_run=0.5 * eps * eps * float(tt[-1]), t_run=float(tt[-1]),
        compute_seconds=time.perf_counter() - wall0, cpu_seconds=time.thread_time() - cpu0)
    out["perturbation"] = np.where(np.arange(series) <= last, d / d0_measured, np.nan)
    out["series_T"] = np.where(np.arange(series) <= last, 0.5 * eps * eps * t_all, np.nan)
    return out
