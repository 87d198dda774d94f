"""Validation campaigns: atlas points sampled by verdict and branch, each run in the full Klein–Gordon chain.

The numerics of one run and its criterion are :mod:`workers.validation`. Here: the sample (:func:`sample_points`,
stratified by (branch, verdict), seeded), the options and their hash, the ``validation`` group's schema
(:func:`template`), the body of a task (:func:`compute_unit`) and the confusion matrix (:func:`confusion`). The
work runs as units of the campaign engine: :class:`sweep.plan.ValidationUnit` (one sample point at one eps),
the task :func:`sweep.runner.run_validation_unit` and the driver :func:`sweep.runner.run_validation`; the group
is written by :mod:`sweep.store` (``create_validation``, ``write_validation_unit``, ``validation_states``,
``open_validation``). Layout (docs/validation.md): ``xarray.open_zarr(store, group="validation")`` with
dimensions ``sample``, ``eps`` and ``step``; per sample the point (``branch``, ``gamma``, ``h``, ``c1``,
``omega``, its atlas indices) and the atlas's ``reduced_verdict`` and rates; per (sample, eps) the chain's
figures of ``workers.validation.RESULT_FIELDS`` with ``chain_verdict`` as the commit marker (0 = not
computed); per (sample, eps, step) the perturbation's growth ``perturbation`` at the slow times ``series_T``.
"""

from __future__ import annotations

import hashlib
import json
import math
from typing import Any

import numpy as np

from sweep.errors import InputError
from workers import validation as wv
from workers import verdict as vd

__all__ = ["GROUP", "COMMIT", "TEMPLATE_ATTR", "STRATA_VERDICTS", "DEFAULTS", "check_options", "options_doc",
           "options_hash", "options_diff", "sample_points", "template", "compute_unit", "unit_arrays",
           "failed_arrays", "confusion", "confusion_rows", "CHAIN_NAMES", "REDUCED_NAMES"]

GROUP = "validation"
COMMIT = "chain_verdict"  # a unit's commit marker: written last; the fill value 0 means not computed
TEMPLATE_ATTR = "sweep_validation_template"  # set to "complete" last when the group's template is written
STRATA_VERDICTS = (vd.STABLE, vd.UNSTABLE, vd.FINITE_SIZE, vd.UNRESOLVED)
REDUCED_NAMES = {v: k for k, v in vd.FLAGS.items() if v in STRATA_VERDICTS}
CHAIN_NAMES = {v: k for k, v in wv.CHAIN_FLAGS.items()}
DEFAULTS = {"size": 40, "seed": 0, "eps": (0.02,), "T": 100.0, "amplitude": 1e-3, "series": 201}
EPS_MAX = 0.5
OPTION_FIELDS = ("size", "seed", "eps", "T", "amplitude", "series")


def check_options(*, size: int, seed: int, eps, T: float, amplitude: float, series: int) -> dict[str, Any]:
    """Validated options (an :class:`InputError` naming the field otherwise)."""
    def whole(name, value, minimum):
        if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < minimum:
            raise InputError(f"`--{name}` must be an integer >= {minimum} (got {value!r}).")
        return int(value)

    size = whole("size", size, 1)
    seed = whole("seed", seed, 0)
    series = whole("series", series, 11)
    eps = [float(e) for e in (eps or DEFAULTS["eps"])]
    for e in eps:
        if not (math.isfinite(e) and 0 < e <= EPS_MAX):
            raise InputError(f"`--eps` must lie in (0, {EPS_MAX:g}] for the chain to follow the reduced model "
                             f"(got {e:g}).")
    if len(set(eps)) != len(eps):
        raise InputError(f"`--eps` values must differ (got {', '.join(f'{e:g}' for e in eps)}).")
    eps = sorted(eps)
    T = float(T)
    if not (math.isfinite(T) and T > 0):
        raise InputError(f"`--T` must be a positive slow time (got {T:g}).")
    amplitude = float(amplitude)
    if not (math.isfinite(amplitude) and 0 < amplitude <= 0.01):
        raise InputError(f"`--amplitude` must lie in (0, 0.01]: a small perturbation, relative to ||psi|| "
                         f"(got {amplitude:g}).")
    return {"size": size, "seed": seed, "eps": eps, "T": T, "amplitude": amplitude, "series": series}


def options_doc(checked: dict[str, Any], atlas_attrs: dict[str, Any]) -> dict[str, Any]:
    """Everything that decides the group's values: the options, the atlas (its spec hash, lattice, solver), the
    criterion's constants. Its hash names the validation campaign."""
    return {**checked,
            "atlas_spec_hash": atlas_attrs.get("sweep_spec_hash"),
            "lattice": {"cells": int(atlas_attrs.get("lattice_cells", 50)),
                        "c2": float(atlas_attrs.get("lattice_c2", 1.0)),
                        "boundary": str(atlas_attrs.get("lattice_boundary", "paper")),
                        "tol": float(atlas_attrs.get("solver_tol", 1e-10)),
                        "max_iter": int(atlas_attrs.get("solver_max_iter", 30))},
            "criterion": {"growth_factor": wv.GROWTH_FACTOR, "persist_factor": wv.PERSIST_FACTOR,
                          "power_drift": wv.POWER_DRIFT, "localization_drop": wv.LOCALIZATION_DROP,
                          "stop_ceiling": wv.STOP_CEILING, "fit_ceiling": wv.FIT_CEILING},
            "version": 1}


def options_hash(options: dict[str, Any]) -> str:
    return hashlib.sha256(json.dumps(options, sort_keys=True).encode()).hexdigest()[:16]


def options_diff(old: dict[str, Any], new: dict[str, Any]) -> list[str]:
    """The fields that differ, as ``name: old -> new`` (the atlas and criterion as one field each)."""
    out = []
    for key in sorted(set(old) | set(new)):
        if old.get(key) != new.get(key):
            name = f"--{key}" if key in OPTION_FIELDS else key
            out.append(f"{name}: {old.get(key)!r} -> {new.get(key)!r}")
    return out


# ---------------------------------------------------------------- the sample
def sample_points(verdict: np.ndarray, branches, size: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Flat indices into the atlas (dims branch, gamma, h, c1, omega) of a sample stratified by (branch, verdict).

    The strata are (branch, v) for v in stable, unstable, finite_size, unresolved, in atlas branch order; each
    non-empty stratum gets an equal share of ``size`` (a stratum smaller than its share gives all its points
    and the rest goes to the others), drawn without replacement by ``numpy.random.default_rng(seed)``, in that
    order. Returns (flat indices in stratum order, then atlas order within a stratum; the stratum of each).
    """
    verdict = np.asarray(verdict)
    strata = []
    for ib in range(verdict.shape[0]):
        for v in STRATA_VERDICTS:
            flat = np.flatnonzero((verdict == v) & (np.arange(verdict.shape[0]) == ib)[:, None, None, None, None])
            if flat.size:
                strata.append((ib, v, flat))
    counts = np.array([s[2].size for s in strata], dtype=int)
    share = np.zeros(len(strata), dtype=int)
    left = min(int(size), int(counts.sum()))
    while left > 0:  # water-filling: equal shares, capped by the stratum sizes
        open_ = np.flatnonzero(share < counts)
        each = max(1, left // open_.size)
        for k in open_:
            take = min(each, counts[k] - share[k], left)
            share[k] += take
            left -= take
            if left == 0:
                break
    rng = np.random.default_rng(seed)
    picked, labels = [], []
    for k, (ib, v, flat) in enumerate(strata):
        chosen = np.sort(rng.choice(flat, size=share[k], replace=False)) if share[k] else flat[:0]
        picked.append(chosen)
        labels.append(np.full(chosen.size, ib * 10 + v, dtype=np.int16))
    if not picked:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int16)
    return np.concatenate(picked).astype(np.int64), np.concatenate(labels)


# ---------------------------------------------------------------- the group's schema
def _attrs(long_name: str, **extra) -> dict[str, Any]:
    return {"long_name": long_name, "units": "1", **extra}


def template(ds, options: dict[str, Any]):
    """The ``validation`` group as an ``xarray.Dataset``: per-sample variables filled in, per-unit ones lazy
    (fill values) with one zarr chunk per (sample, eps) in ``encoding``."""
    import dask.array as da
    import xarray as xr

    verdict = np.asarray(ds["verdict"].values)
    flat, strata = sample_points(verdict, ds["branch"].values, options["size"], options["seed"])
    idx = np.unravel_index(flat, verdict.shape)
    n, k, m = flat.size, len(options["eps"]), options["series"]

    def take(name):
        return np.asarray(ds[name].values)[idx]

    axes = {name: np.asarray(ds[name].values)[i] for name, i in zip(("branch", "gamma", "h", "c1", "omega"), idx)}
    data = {
        "branch": ("sample", axes["branch"].astype(np.int8), _attrs("phase-locked branch s")),
        "gamma": ("sample", axes["gamma"].astype(float), _attrs("damping Gamma")),
        "h": ("sample", axes["h"].astype(float), _attrs("parametric drive amplitude h")),
        "c1": ("sample", axes["c1"].astype(float), _attrs("intra-cell coupling c1")),
        "omega": ("sample", axes["omega"].astype(float), _attrs("drive frequency omega")),
        "reduced_verdict": ("sample", take("verdict").astype(np.int8),
                            _attrs("the atlas's verdict at the point (the reduced model)",
                                   flag_values=list(vd.FLAG_VALUES), flag_meanings=vd.FLAG_MEANINGS)),
        "atlas_max_re_lambda": ("sample", take("max_re_lambda").astype(float),
                                _attrs("the atlas's max Re lambda at the point (reference lattice)")),
        "atlas_leading_imag": ("sample", take("leading_imag").astype(float),
                               _attrs("the atlas's Im lambda of the leading eigenvalue")),
        "stratum": ("sample", strata, _attrs("the sample's stratum: 10 x (branch index) + reduced verdict")),
    }
    for name, i in zip(("branch", "gamma", "h", "c1", "omega"), idx):
        data[f"index_{name}"] = ("sample", i.astype(np.int32), _attrs(f"index of the point along the atlas's {name}"))
    variables = {key: xr.Variable((dims,), vals, attrs=at) for key, (dims, vals, at) in data.items()}
    for name, long_name in wv.RESULT_FIELDS.items():
        if name == COMMIT:
            arr = da.zeros((n, k), dtype=np.int8, chunks=(max(n, 1), k))
            at = _attrs(long_name, flag_values=list(wv.CHAIN_FLAGS.values()), flag_meanings=" ".join(wv.CHAIN_FLAGS),
                        comment="0 (the fill value): not computed; the unit's commit marker, written last")
            fill = 0
        else:
            arr = da.full((n, k), np.nan, dtype=float, chunks=(max(n, 1), k))
            at, fill = _attrs(long_name), np.nan
        var = xr.Variable(("sample", "eps"), arr, attrs=at)
        var.encoding = {"chunks": (1, 1), "fill_value": fill}
        variables[name] = var
    for name, long_name in (("perturbation", "d(t) / d(0): distance between the perturbed and the reference chain"),
                            ("series_T", "slow time T = eps^2 t / 2 of the perturbation series")):
        var = xr.Variable(("sample", "eps", "step"), da.full((n, k, m), np.nan, chunks=(max(n, 1), k, m)),
                          attrs=_attrs(long_name))
        var.encoding = {"chunks": (1, 1, m), "fill_value": np.nan}
        variables[name] = var
    coords = {"sample": ("sample", np.arange(n, dtype=np.int32), _attrs("sample point")),
              "eps": ("eps", np.asarray(options["eps"], dtype=float), _attrs("epsilon of the pendulum chain")),
              "step": ("step", np.arange(m, dtype=np.int32), _attrs("output time index"))}
    attrs = {"title": "validation of the reduced model's verdicts in the Klein-Gordon pendulum chain",
             "options": json.dumps(options, sort_keys=True), "options_hash": options_hash(options),
             "criterion": ("docs/validation.md; workers.validation: grows if max d / d(0) >= e^3; persists if the "
                           "trend of d over the run is at most 2x and the power (5 %) and localization (0.05) of "
                           "the perturbed chain stay; lost if they do not; unresolved otherwise"),
             "T_end": options["T"], "amplitude": options["amplitude"], "seed": options["seed"], "size": n}
    return xr.Dataset(variables, coords=coords, attrs=attrs)


# ---------------------------------------------------------------- a unit's computation
def compute_unit(unit, options: dict[str, Any]) -> dict[str, Any]:
    """The body of a validation task: :func:`workers.validation.validate_point` at the unit's point and eps."""
    lat = options["lattice"]
    return wv.validate_point(unit.omega, unit.c1, unit.h, unit.gamma, unit.branch, eps=unit.eps, T=options["T"],
                             amplitude=options["amplitude"], series=options["series"], cells=lat["cells"],
                             c2=lat["c2"], boundary=lat["boundary"], tol=lat["tol"], max_iter=lat["max_iter"])


def unit_arrays(result: dict[str, Any]) -> dict[str, np.ndarray]:
    """A unit's result as the arrays of its region: (1, 1) per figure, (1, 1, series) per series."""
    out = {}
    for name in wv.RESULT_FIELDS:
        dtype = np.int8 if name == COMMIT else float
        out[name] = np.full((1, 1), result[name], dtype=dtype)
    for name in ("perturbation", "series_T"):
        out[name] = np.asarray(result[name], dtype=float)[None, None, :]
    return out


def failed_arrays(series: int) -> dict[str, np.ndarray]:
    """The region of a unit whose task raised or kept killing workers: NaN, the verdict ``failed``."""
    result = {name: float("nan") for name in wv.RESULT_FIELDS}
    result[COMMIT] = wv.FAILED
    result["perturbation"] = result["series_T"] = np.full(series, np.nan)
    return unit_arrays(result)


# ---------------------------------------------------------------- the confusion matrix
def confusion(val) -> Any:
    """Counts of (reduced verdict, chain verdict) per branch and eps: an ``xarray.DataArray`` with dims
    (branch, eps, reduced, chain); ``chain`` includes ``not_computed`` (units still pending)."""
    import xarray as xr

    branches = [int(b) for b in sorted(set(int(x) for x in val["branch"].values), reverse=True)]
    reduced = list(REDUCED_NAMES)
    chain = list(CHAIN_NAMES)
    counts = np.zeros((len(branches), val.sizes["eps"], len(reduced), len(chain)), dtype=np.int64)
    b = np.asarray(val["branch"].values)
    rv = np.asarray(val["reduced_verdict"].values)
    cv = np.asarray(val[COMMIT].values)
    for i, br in enumerate(branches):
        for j in range(val.sizes["eps"]):
            for r, rcode in enumerate(reduced):
                sel = (b == br) & (rv == rcode)
                for c, ccode in enumerate(chain):
                    counts[i, j, r, c] = int(np.sum(cv[sel, j] == ccode))
    return xr.DataArray(counts, dims=("branch", "eps", "reduced", "chain"),
                        coords={"branch": branches, "eps": val["eps"].values,
                                "reduced": [REDUCED_NAMES[r] for r in reduced],
                                "chain": [CHAIN_NAMES[c] for c in chain]},
                        name="count", attrs={"long_name": "sample points by reduced verdict and chain verdict"})


def confusion_rows(val) -> list[dict[str, Any]]:
    """The confusion matrix as JSON-ready records, one per (branch, eps, reduced verdict), with the median
    chain/reduced rate ratio over the points whose chain verdict is ``grows``."""
    cm = confusion(val)
    b = np.asarray(val["branch"].values)
    rv = np.asarray(val["reduced_verdict"].values)
    rows = []
    for br in cm.branch.values:
        for j, e in enumerate(cm.eps.values):
            for rname in cm.reduced.values:
                sel = (b == br) & (rv == vd.FLAGS[str(rname)])
                grows = sel & (np.asarray(val[COMMIT].values[:, j]) == wv.GROWS)
                ratio = np.asarray(val["rate_ratio"].values[:, j])[grows]
                rows.append({"branch": int(br), "eps": float(e), "reduced": str(rname), "samples": int(sel.sum()),
                             **{str(c): int(cm.sel(branch=br, eps=e, reduced=rname, chain=c)) for c in cm.chain.values},
                             "median_rate_ratio_grows": float(np.median(ratio)) if ratio.size else None})
    return rows


def committed_points(ds) -> int:
    """Points of the atlas with a verdict the sample draws from (stable, unstable, finite_size, unresolved)."""
    return int(np.isin(np.asarray(ds["verdict"].values), STRATA_VERDICTS).sum())


__all__ += ["committed_points"]
