"""Time evolution of a perturbed edge state, in the reduced lattice and in the full pendulum chain.

``simulate(...)`` computes the stationary state (as ``sweep point`` does), perturbs it along its
leading eigenmode or by seeded noise, evolves it in the reduced model (eq:ssh-pddnls) or in the
Klein–Gordon chain (eq:nondim), and returns an ``xarray.Dataset`` on the reduced model's slow time
``T`` (T = eps^2 t / 2 for the chain, PHYSICS.md section 6) and the lattice ``site``:

    amplitude(T, site)   |psi_n| in reduced units; for the chain the demodulated envelope of u_n
                         divided by 2 sqrt(2) eps (``workers.dynamics_kg.demodulate``)
    psi_real, psi_imag   the complex amplitude (for the chain: demodulated at Omega / 2)
    power(T)             sum_n |psi_n|^2
    deviation(T)         ||psi(T) - psi_stationary||_2, whose growth the summary fits
    perturbation(T)      chain only (``reference=True``): ||psi(T) - psi_unperturbed(T)||_2, the distance
                         to the chain started on psi_stationary itself; ``reference_deviation(T)`` is
                         that run's own distance to psi_stationary
    edge_amplitude(T)    |psi_1|;  localization(T): fraction of the power on the first quarter
    u, du_dt (T, site)   chain only: the raw displacement and velocity at the output times

with the parameters and provenance as attributes. ``save_dataset`` writes netCDF (``.nc``) or zarr
(``.zarr``); ``summary`` gives the numbers ``sweep simulate --json`` prints.
"""

from __future__ import annotations

import math
import time

import numpy as np

from sweep.errors import InputError

__all__ = ["MODELS", "PERTURBATIONS", "simulate", "summary", "fit_growth_rate", "save_dataset"]

MODELS = ("reduced", "kg")
PERTURBATIONS = ("eigenmode", "noise")
REDUCED_INTEGRATORS = ("rk4", "adaptive")
KG_INTEGRATORS = ("saba",)
DT_LIMITS = {"reduced": 0.2, "kg": 1.0}  # largest accepted steps (in T for RK4, in t for the chain)


def _finite(name, value) -> float:
    try:
        value = float(value)
    except (TypeError, ValueError):
        raise InputError(f"`{name}` must be a number (got {value!r}).") from None
    if not math.isfinite(value):
        raise InputError(f"`{name}` must be a finite number (got {value}).")
    return value


def _positive(name, value) -> float:
    value = _finite(name, value)
    if value <= 0:
        raise InputError(f"`{name}` must be positive (got {value:g}).")
    return value


def _choice(name, value, allowed):
    if value not in allowed:
        raise InputError(f"`{name}` must be one of {', '.join(map(str, allowed))} (got {value!r}).")
    return value


def _int(name, value, minimum: int) -> int:
    if isinstance(value, bool) or int(value) != value or int(value) < minimum:
        raise InputError(f"`{name}` must be an integer >= {minimum} (got {value!r}).")
    return int(value)


def _provenance() -> dict:
    import importlib.metadata as md
    import subprocess
    from pathlib import Path

    from workers import __version__

    out = {"sweep_version": __version__, "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    for pkg in ("numpy", "scipy", "numba", "xarray"):
        try:
            out[f"{pkg}_version"] = md.version(pkg)
        except md.PackageNotFoundError:
            out[f"{pkg}_version"] = "absent"
    try:
        rev = subprocess.run(["git", "rev-parse", "HEAD"], cwd=Path(__file__).resolve().parent,
                             capture_output=True, text=True, timeout=5)
        out["git_revision"] = rev.stdout.strip() if rev.returncode == 0 else "unknown"
    except (OSError, subprocess.SubprocessError):
        out["git_revision"] = "unknown"
    return out


def _progress(enabled: bool, total: int, desc: str):
    """A tqdm bar (to stderr) and the callback that advances it to ``done``; a no-op when disabled."""
    if not enabled:
        return None, None
    from tqdm import tqdm

    bar = tqdm(total=total, desc=desc, unit="sample", leave=False, mininterval=0.5)

    def update(done: int) -> None:
        bar.update(done - bar.n)

    return bar, update


def fit_growth_rate(times: np.ndarray, deviation: np.ndarray, *, start: float = 0.0,
                    ceiling: float | None = None) -> tuple[float, float, float]:
    """Least-squares slope of log(deviation) over [start, first time deviation > ceiling).

    For a complex-pair instability the deviation oscillates at twice Im lambda about the exponential;
    the fit over many periods averages that out. Returns (rate, T_first, T_last); NaNs if fewer than
    five usable samples.
    """
    times = np.asarray(times, dtype=float)
    d = np.asarray(deviation, dtype=float)
    keep = (times >= start) & np.isfinite(d) & (d > 0)
    if ceiling is not None:
        over = np.flatnonzero((d > ceiling) & (times >= start))
        if over.size:
            keep &= times < times[over[0]]
    if keep.sum() < 5:
        return float("nan"), float("nan"), float("nan")
    slope, _ = np.polyfit(times[keep], np.log(d[keep]), 1)
    return float(slope), float(times[keep][0]), float(times[keep][-1])


def simulate(*, model: str = "reduced", omega: float, c1: float, h: float = 0.0, gamma: float = 0.0,
             branch: int = 1, cells: int = 50, c2: float = 1.0, boundary: str = "paper",
             method: str = "phase-locked", eps: float = 0.02, T: float = 100.0, perturb: str = "eigenmode",
             amplitude: float = 1e-3, seed: int = 0, integrator: str | None = None, samples: int = 401,
             dt: float | None = None, order: int | None = None, reference: bool = True, progress: bool = False):
    """Evolve a perturbed stationary edge state; return an ``xarray.Dataset`` on (T, site).

    Parameters
    ----------
    model : "reduced" (eq:ssh-pddnls) or "kg" (eq:nondim, the full pendulum chain)
    omega, c1, h, gamma, branch, cells, c2, boundary, method : the state, as for ``sweep point``
    eps : the chain's small parameter (model "kg" only)
    T : final slow time, in the reduced model's units (the chain runs to t = 2 T / eps^2)
    perturb, amplitude, seed : psi(0) = psi_s + amplitude * e, ||e||_2 = 1, with e the leading eigenmode
        (``EdgeState.mode_psi``) or complex Gaussian noise from ``numpy.random.default_rng(seed)``
    integrator : reduced: "rk4" (default, fixed step ``dt``, default 0.01) or "adaptive" (DOP853,
        rtol 1e-10); kg: "saba" (SABA_n splitting, ``order`` n, default 2, step ``dt`` in t, default 0.25)
    samples : number of output times, equally spaced on [0, T]
    reference : kg only: also run the unperturbed chain from psi_s and store ``perturbation(T)``, the
        distance between the two runs. The chain's own stationary state differs from psi_s by O(eps^2),
        so the distance to psi_s alone has that floor; the difference of the two runs has none.
    progress : show a tqdm progress bar on stderr
    """
    import xarray as xr

    from workers import status as st
    from workers.lattice import BOUNDARIES
    from workers.states import METHODS, solve_point

    _choice("model", model, MODELS)
    omega = _finite("omega", omega)
    c1 = _positive("c1", c1)
    c2 = _positive("c2", c2)
    h = _finite("h", h)
    gamma = _finite("gamma", gamma)
    if gamma < 0:
        raise InputError(f"`gamma` must be >= 0 (got {gamma:g}).")
    _choice("branch", branch, (1, -1))
    cells = _int("cells", cells, 2)
    _choice("boundary", boundary, BOUNDARIES)
    _choice("method", method, METHODS)
    eps = _positive("eps", eps)
    if eps > 0.5:
        raise InputError(f"`eps` must be at most 0.5 for the chain to follow the reduced model (got {eps:g}).")
    T = _positive("T", T)
    _choice("perturb", perturb, PERTURBATIONS)
    amplitude = _finite("amplitude", amplitude)
    if amplitude < 0:
        raise InputError(f"`amplitude` must be >= 0 (got {amplitude:g}).")
    seed = _int("seed", seed, 0)
    samples = _int("samples", samples, 2)
    if integrator is None:
        integrator = "rk4" if model == "reduced" else "saba"
    _choice("integrator", integrator, REDUCED_INTEGRATORS if model == "reduced" else KG_INTEGRATORS)
    if dt is not None:
        dt = _positive("dt", dt)
        limit = DT_LIMITS[model]
        if dt > limit:
            raise InputError(f"`dt` must be at most {limit:g} for the {model} model (got {dt:g}): "
                             + ("RK4 step in T" if model == "reduced" else "the fast period is 2 pi") + ".")
    if order is not None:
        if model != "kg":
            raise InputError("`order` (of the SABA splitting) applies to the kg model only.")
        order = _int("order", order, 1)
    if not c1 < c2:
        raise InputError(f"`c1` must be below `c2` = {c2:g} for a topological edge (got {c1:g}).")
    if abs(h) < gamma:
        raise InputError(f"`h` must satisfy |h| >= gamma = {gamma:g} for a phase-locked state (got {h:g}).")

    state = solve_point(omega, c1, h, gamma, branch, cells=cells, c2=c2, boundary=boundary, method=method)
    if state.status != st.OK:
        name = {v: k for k, v in st.FLAGS.items()}.get(state.status, str(state.status))
        raise InputError(f"no edge state at omega = {omega:g}, c1 = {c1:g}, h = {h:g}, gamma = {gamma:g}, "
                         f"branch {branch}: status {name}.")
    lat = state.lattice
    psi_s = np.asarray(state.psi, dtype=complex)
    if perturb == "eigenmode":
        e = state.mode_psi()
        if e is None or not np.all(np.isfinite(e)):
            raise InputError("the leading eigenmode of this state is not available; use `--perturb noise`.")
    else:
        rng = np.random.default_rng(seed)
        e = rng.standard_normal(lat.sites) + 1j * rng.standard_normal(lat.sites)
        e /= np.linalg.norm(e)
    psi0 = psi_s + amplitude * e
    lam = complex(state.spectrum.leading)

    attrs = dict(model=model, omega=omega, c1=c1, c2=c2, h=h, gamma=gamma, branch=int(branch), cells=cells,
                 boundary=boundary, method=method, sites=int(lat.sites), T_end=T, perturb=perturb,
                 perturbation_amplitude=amplitude, seed=seed, integrator=integrator,
                 leading_eigenvalue_real=lam.real, leading_eigenvalue_imag=lam.imag,
                 stationary_power=float(np.sum(np.abs(psi_s) ** 2)), stationary_residual=float(state.residual),
                 time_convention="T is the reduced model's slow time; for the chain T = eps^2 t / 2")
    bar, callback = _progress(progress, samples - 1, f"simulate {model}")
    wall = time.perf_counter()
    extra: dict = {}
    try:
        if model == "reduced":
            from workers.dynamics_reduced import DEFAULT_DT, integrate_reduced

            times, psi, info = integrate_reduced(psi0, lat.kappa, omega, gamma, h, T, samples,
                                                 integrator=integrator, dt=dt or DEFAULT_DT, callback=callback)
            attrs.update({k: v for k, v in info.items() if k != "integrator"})
        else:
            from workers import dynamics_kg as kg

            params = kg.kg_parameters(lat, eps, omega, gamma, h)
            u0, v0 = kg.initial_condition(psi0, eps)
            t_end = 2.0 * T / (eps * eps)
            kw = dict(dt=dt or kg.DEFAULT_DT, order=order or kg.DEFAULT_ORDER)
            t, u, v, info = kg.integrate_kg(u0, v0, params, t_end, samples, callback=callback, **kw)
            times = 0.5 * eps * eps * t
            times[-1] = T
            psi = kg.demodulate(u, v, t, params)
            reference = bool(reference) and amplitude > 0  # unperturbed: the run is its own reference
            if reference:
                if bar is not None:
                    bar.set_description("simulate kg (unperturbed reference)")
                    bar.reset()
                ur, vr = kg.initial_condition(psi_s, eps)
                _, ur, vr, _ = kg.integrate_kg(ur, vr, params, t_end, samples, callback=callback, **kw)
                psi_ref = kg.demodulate(ur, vr, t, params)
                extra["perturbation"] = np.linalg.norm(psi - psi_ref, axis=1)
                extra["reference_deviation"] = np.linalg.norm(psi_ref - psi_s, axis=1)
            attrs.update(eps=eps, t_end=t_end, drive_frequency=params.drive_frequency, detuning=params.delta,
                         carrier_frequency=params.carrier, dt=info["dt"], steps=int(info["steps"]),
                         splitting_order=int(info["order"]), kg_integrator=info["method"],
                         kg_growth_rate_predicted=0.5 * eps * eps * lam.real, reference_run=int(reference),
                         initial_condition="u = 2 sqrt(2) eps Re psi, u' = -2 sqrt(2) eps Im psi",
                         envelope="psi = (u - i u'/(Omega/2)) exp(-i Omega t/2) / (2 sqrt(2) eps)")
            extra.update(t=t, u=u, v=v)
    finally:
        if bar is not None:
            bar.close()
    attrs["wall_time_s"] = time.perf_counter() - wall
    attrs.update(_provenance())

    site = np.arange(lat.sites, dtype=np.int32)
    amp = np.abs(psi)
    pw = np.sum(amp * amp, axis=1)
    q = lat.quarter
    dims = ("T", "site")
    data = {
        "amplitude": (dims, amp, {"long_name": "envelope amplitude |psi_n| (reduced units)", "units": "1"}),
        "psi_real": (dims, psi.real, {"long_name": "Re psi_n", "units": "1"}),
        "psi_imag": (dims, psi.imag, {"long_name": "Im psi_n", "units": "1"}),
        "power": (("T",), pw, {"long_name": "power P = sum |psi_n|^2", "units": "1"}),
        "deviation": (("T",), np.linalg.norm(psi - psi_s, axis=1),
                      {"long_name": "distance ||psi - psi_stationary||_2", "units": "1"}),
        "edge_amplitude": (("T",), amp[:, 0], {"long_name": "edge amplitude |psi_1|", "units": "1"}),
        "localization": (("T",), np.sum(amp[:, :q] ** 2, axis=1) / pw,
                         {"long_name": "fraction of the power on the first quarter of the lattice", "units": "1"}),
        "stationary_real": (("site",), psi_s.real, {"long_name": "Re psi of the stationary state", "units": "1"}),
        "stationary_imag": (("site",), psi_s.imag, {"long_name": "Im psi of the stationary state", "units": "1"}),
    }
    coords = {"T": ("T", times, {"long_name": "slow time T of the reduced model", "units": "1"}),
              "site": ("site", site, {"long_name": "lattice site n - 1 (0-based)", "units": "1"})}
    if extra:
        coords["t"] = ("T", extra["t"], {"long_name": "time t of the pendulum chain (eq:nondim)", "units": "1"})
        data["u"] = (dims, extra["u"], {"long_name": "pendulum angle u_n at the output times", "units": "rad"})
        data["du_dt"] = (dims, extra["v"], {"long_name": "angular velocity u_n' at the output times", "units": "rad"})
    if "perturbation" in extra:
        data["perturbation"] = (("T",), extra["perturbation"],
                                {"long_name": "distance ||psi - psi_unperturbed||_2 to the unperturbed chain",
                                 "units": "1"})
        data["reference_deviation"] = (("T",), extra["reference_deviation"],
                                       {"long_name": "distance ||psi_unperturbed - psi_stationary||_2 of the "
                                                     "unperturbed chain", "units": "1"})
    ds = xr.Dataset(data, coords=coords, attrs=attrs)
    return ds


def summary(ds) -> dict:
    """The numbers ``sweep simulate --json`` prints: fitted and predicted growth, end state."""
    a = ds.attrs
    times = ds["T"].values
    dev = ds["deviation"].values
    start = 0.0 if a["perturb"] == "eigenmode" else 0.2 * float(times[-1])
    ceiling = 0.1 * math.sqrt(a["stationary_power"])
    if "perturbation" in ds:
        # the growth of the difference to the unperturbed run while that run stays within 1 % of psi_s
        # (it starts O(eps^2) away and drifts off an unstable state; beyond that the linearization about
        # it is no longer the one about psi_s) and the perturbed run within 10 %
        pert = ds["perturbation"].values.copy()
        ref = ds["reference_deviation"].values
        pert[(np.maximum.accumulate(ref) > 0.1 * ceiling) | (np.maximum.accumulate(dev) > ceiling)] = np.inf
        rate, t0, t1 = fit_growth_rate(times, pert, start=start, ceiling=ceiling)
    else:
        rate, t0, t1 = fit_growth_rate(times, dev, start=start, ceiling=ceiling)

    def clean(x):
        x = float(x)
        return x if math.isfinite(x) else None

    out = {
        "model": a["model"],
        "omega": a["omega"], "c1": a["c1"], "h": a["h"], "gamma": a["gamma"], "branch": a["branch"],
        "cells": a["cells"], "c2": a["c2"], "boundary": a["boundary"], "method": a["method"],
        "T": a["T_end"], "perturb": a["perturb"], "amplitude": a["perturbation_amplitude"], "seed": a["seed"],
        "integrator": a["integrator"],
        "leading_eigenvalue": [a["leading_eigenvalue_real"], a["leading_eigenvalue_imag"]],
        "growth_rate_predicted": a["leading_eigenvalue_real"],
        "growth_rate_fitted": clean(rate),
        "fit_window": [clean(t0), clean(t1)],
        "edge_amplitude_start": clean(ds["edge_amplitude"].values[0]),
        "edge_amplitude_end": clean(ds["edge_amplitude"].values[-1]),
        "localization_start": clean(ds["localization"].values[0]),
        "localization_end": clean(ds["localization"].values[-1]),
        "power_start": clean(ds["power"].values[0]),
        "power_end": clean(ds["power"].values[-1]),
        "deviation_end": clean(dev[-1]),
        "wall_time_s": clean(a["wall_time_s"]),
    }
    if a["model"] == "kg":
        out["eps"] = a["eps"]
        out["t_end"] = a["t_end"]
        out["growth_rate_fitted_per_t"] = clean(0.5 * a["eps"] ** 2 * rate)
        out["growth_rate_predicted_per_t"] = a["kg_growth_rate_predicted"]
    return out


def save_dataset(ds, path) -> None:
    """Write ``ds`` as netCDF (``.nc``; netCDF4 if available, else netCDF3 via scipy) or zarr (``.zarr``)."""
    from pathlib import Path

    p = Path(path)
    if p.suffix == ".nc":
        import importlib.util

        engine = next((e for e, mod in (("netcdf4", "netCDF4"), ("h5netcdf", "h5netcdf"))
                       if importlib.util.find_spec(mod) is not None), "scipy")
        ds.to_netcdf(p, engine=engine)
    elif p.suffix == ".zarr":
        import warnings

        with warnings.catch_warnings():  # zarr 3 warns that consolidated metadata is not in its spec yet
            warnings.filterwarnings("ignore", message=".*[Cc]onsolidated metadata.*")
            ds.to_zarr(p, mode="w", consolidated=True)
    else:
        raise InputError(f"`out` must end in .nc (netCDF) or .zarr (got {str(path)!r}).")
