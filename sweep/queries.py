"""Queries on an atlas (plain xarray in, plain xarray out).

Stability (PHYSICS.md section 5) is the atlas's ``verdict`` (``workers.verdict``): stable means status ok and
``max_re_lambda <= stability_tolerance`` on the reference lattice; an instability is ``unstable`` (its growth
rate converges as the lattice grows), ``finite_size`` (it falls toward zero) or ``unresolved``. The tolerance is
the one of ``workers.verdict.stability_tolerance``, written into the atlas attributes (``stability_tolerance``);
every result carries it as its ``tol`` attribute. Passing another ``tol`` thresholds ``max_re_lambda`` on the
reference lattice instead (the verdict was judged at the atlas's tolerance). Points without a state
(status != ok) are neither stable nor unstable: the masks are False there and the fractions count only the
points with a state. An atlas written before the verdict existed has no ``verdict``: its stable mask is the
threshold, and its verdict counts are missing (NaN).
"""

from __future__ import annotations

import numpy as np
import xarray as xr

from workers import status as st
from workers import verdict as vd
from workers.verdict import STABILITY_TOL, stability_tolerance

__all__ = ["STABILITY_TOL", "stability_tolerance", "atlas_tolerance", "verdict_mask", "stable_mask",
           "stable_fraction", "verdict_counts", "largest_growth", "summary", "summary_rows"]

GROUP_DIMS = ("branch", "gamma", "h")


def atlas_tolerance(ds: xr.Dataset) -> float:
    """The stability tolerance the atlas's verdict was judged with (its attribute; the current one if absent)."""
    return float(ds.attrs.get("stability_tolerance", STABILITY_TOL))


def _uses_verdict(ds: xr.Dataset, tol: float | None) -> bool:
    return "verdict" in ds.data_vars and (tol is None or tol == atlas_tolerance(ds))


def verdict_mask(ds: xr.Dataset, name: str) -> xr.DataArray:
    """True where the verdict is ``name`` (one of ``workers.verdict.FLAGS``: stable, unstable, finite_size, ...)."""
    if name not in vd.FLAGS:
        raise ValueError(f"`name` must be one of {', '.join(vd.FLAGS)} (got {name!r})")
    mask = ds["verdict"] == vd.FLAGS[name]
    mask.name = name
    return mask


def stable_mask(ds: xr.Dataset, tol: float | None = None) -> xr.DataArray:
    """True where a state exists (status ok) and it is stable: the verdict ``stable`` (at the atlas's tolerance),
    or ``max_re_lambda <= tol`` for another ``tol``."""
    if _uses_verdict(ds, tol):
        tol = atlas_tolerance(ds)
        mask = (ds["status"] == st.OK) & (ds["verdict"] == vd.STABLE)
        how = f"verdict == stable (status ok and max_re_lambda <= {tol:g})"
    else:
        tol = atlas_tolerance(ds) if tol is None else tol
        mask = (ds["status"] == st.OK) & (ds["max_re_lambda"] <= tol)
        how = f"status == ok and max_re_lambda <= {tol:g}"
    mask.name = "stable"
    mask.attrs = {"long_name": "a stationary edge state exists and is linearly stable", "units": "1",
                  "tol": tol, "comment": how}
    return mask


def verdict_counts(ds: xr.Dataset) -> xr.Dataset:
    """Per (branch, gamma, h): the number of points of each verdict (``stable``, ``unstable``, ``finite_size``,
    ``unresolved``); NaN for an atlas without a verdict."""
    out = {}
    for name in ("stable", "unstable", "finite_size", "unresolved"):
        if "verdict" in ds.data_vars:
            out[name] = (ds["verdict"] == vd.FLAGS[name]).sum(("c1", "omega"))
        else:
            out[name] = xr.full_like(ds["status"].isel(c1=0, omega=0, drop=True), np.nan, dtype=float)
        out[name].attrs = {"long_name": f"points with the verdict {name}", "units": "1"}
    return xr.Dataset(out)


def stable_fraction(ds: xr.Dataset, tol: float | None = None) -> xr.DataArray:
    """Per (branch, gamma, h): stable points / points with a state (NaN where no point has a state)."""
    ok = (ds["status"] == st.OK).sum(("c1", "omega"))
    stable = stable_mask(ds, tol).sum(("c1", "omega"))
    frac = (stable / ok.where(ok > 0)).rename("stable_fraction")
    frac.attrs = {"long_name": "fraction of the states that are stable", "units": "1",
                  "tol": atlas_tolerance(ds) if tol is None else tol}
    return frac


def largest_growth(ds: xr.Dataset) -> xr.Dataset:
    """Per (branch, gamma, h): the largest growth rate ``max_re_lambda`` over (c1, omega), and where it is.

    Returns a Dataset with ``max_re_lambda``, ``leading_imag``, ``c1_at``, ``omega_at`` (NaN where no state).
    """
    lam = ds["max_re_lambda"].where(ds["status"] == st.OK).load()
    stacked = lam.stack(point=("c1", "omega"))
    valid = stacked.notnull().any("point")
    filled = stacked.fillna(-np.inf)
    idx = filled.argmax("point")
    best = stacked.isel(point=idx)
    imag = ds["leading_imag"].load().stack(point=("c1", "omega")).isel(point=idx)
    out = xr.Dataset({
        "max_re_lambda": best.drop_vars(["point", "c1", "omega"]).where(valid),
        "leading_imag": imag.drop_vars(["point", "c1", "omega"]).where(valid),
        "c1_at": xr.DataArray(stacked["c1"].values[idx.values], dims=idx.dims, coords=idx.coords).where(valid),
        "omega_at": xr.DataArray(stacked["omega"].values[idx.values], dims=idx.dims, coords=idx.coords).where(valid),
    })
    out["max_re_lambda"].attrs = {"long_name": "largest growth rate over (c1, omega)", "units": "1"}
    out["c1_at"].attrs = {"long_name": "c1 of the largest growth rate", "units": "1"}
    out["omega_at"].attrs = {"long_name": "omega of the largest growth rate", "units": "1"}
    return out


def summary(ds: xr.Dataset, tol: float | None = None) -> xr.Dataset:
    """Per (branch, gamma, h): points, states, stable fraction, the verdict counts, largest growth rate and where."""
    status = ds["status"].load()
    out = largest_growth(ds)
    out["points"] = xr.full_like(status.isel(c1=0, omega=0, drop=True), status.sizes["c1"] * status.sizes["omega"],
                                 dtype=np.int64)
    out["computed"] = (status != st.NOT_COMPUTED).sum(("c1", "omega"))
    out["states"] = (status == st.OK).sum(("c1", "omega"))
    out["failed"] = (status == st.FAILED).sum(("c1", "omega"))
    out["stable_fraction"] = stable_fraction(ds, tol)
    counts = verdict_counts(ds)
    for name in ("unstable", "finite_size", "unresolved"):
        out[name] = counts[name]
    out.attrs["tol"] = atlas_tolerance(ds) if tol is None else tol
    return out


def summary_rows(ds, tol: float | None = None) -> list[dict]:
    """The rows of ``sweep show`` (and the service's ``/summary``): one dict per (branch, gamma, h),
    NaN as None, from :func:`summary`."""
    import math

    def num(x):
        v = float(x)
        return None if math.isnan(v) else v

    summ = summary(ds, tol).load()
    rows = []
    for b in summ["branch"].values:
        for g in summ["gamma"].values:
            for h in summ["h"].values:
                r = summ.sel(branch=b, gamma=g, h=h)
                rows.append({"branch": int(b), "gamma": float(g), "h": float(h), "points": int(r["points"]),
                             "computed": int(r["computed"]), "states": int(r["states"]), "failed": int(r["failed"]),
                             "stable_fraction": num(r["stable_fraction"]),
                             **{k: (None if math.isnan(float(r[k])) else int(r[k]))
                                for k in ("unstable", "finite_size", "unresolved")},
                             "max_re_lambda": num(r["max_re_lambda"]),
                             "omega_at": num(r["omega_at"]), "c1_at": num(r["c1_at"])})
    return rows
