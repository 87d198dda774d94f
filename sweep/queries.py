"""Queries on an atlas (plain xarray in, plain xarray out).

Stability (PHYSICS.md section 5): a state is stable iff ``max_re_lambda <= tol``. The default
``tol = 1e-8`` is above the round-off of the Hamiltonian eigenvalues (about 1e-12) and far below the
growth rates of real instabilities; the tolerance used is stored as the ``tol`` attribute of every
result. Points without a state (status != ok) are neither stable nor unstable: the mask is False there
and the fractions count only the points with a state.
"""

from __future__ import annotations

import numpy as np
import xarray as xr

from workers import status as st

__all__ = ["STABILITY_TOL", "stable_mask", "stable_fraction", "largest_growth", "summary", "summary_rows"]

STABILITY_TOL = 1e-8
GROUP_DIMS = ("branch", "gamma", "h")


def stable_mask(ds: xr.Dataset, tol: float = STABILITY_TOL) -> xr.DataArray:
    """True where a state exists (status ok) and ``max_re_lambda <= tol``."""
    mask = (ds["status"] == st.OK) & (ds["max_re_lambda"] <= tol)
    mask.name = "stable"
    mask.attrs = {"long_name": "a stationary edge state exists and is linearly stable", "units": "1",
                  "tol": tol, "comment": f"status == ok and max_re_lambda <= {tol:g}"}
    return mask


def stable_fraction(ds: xr.Dataset, tol: float = STABILITY_TOL) -> xr.DataArray:
    """Per (branch, gamma, h): stable points / points with a state (NaN where no point has a state)."""
    ok = (ds["status"] == st.OK).sum(("c1", "omega"))
    stable = stable_mask(ds, tol).sum(("c1", "omega"))
    frac = (stable / ok.where(ok > 0)).rename("stable_fraction")
    frac.attrs = {"long_name": "fraction of the states that are stable", "units": "1", "tol": tol}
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


def summary(ds: xr.Dataset, tol: float = STABILITY_TOL) -> xr.Dataset:
    """Per (branch, gamma, h): points, states, stable fraction, largest growth rate and where it is."""
    status = ds["status"].load()
    out = largest_growth(ds)
    out["points"] = xr.full_like(status.isel(c1=0, omega=0, drop=True), status.sizes["c1"] * status.sizes["omega"],
                                 dtype=np.int64)
    out["computed"] = (status != st.NOT_COMPUTED).sum(("c1", "omega"))
    out["states"] = (status == st.OK).sum(("c1", "omega"))
    out["failed"] = (status == st.FAILED).sum(("c1", "omega"))
    out["stable_fraction"] = stable_fraction(ds, tol)
    out.attrs["tol"] = tol
    return out


def summary_rows(ds, tol: float = STABILITY_TOL) -> list[dict]:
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
                             "stable_fraction": num(r["stable_fraction"]), "max_re_lambda": num(r["max_re_lambda"]),
                             "omega_at": num(r["omega_at"]), "c1_at": num(r["c1_at"])})
    return rows
