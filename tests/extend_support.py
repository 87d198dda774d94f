"""Helpers of the extension tests: a small base atlas, grown specs, and the comparison with a scratch atlas."""

from __future__ import annotations

import copy
import os
from pathlib import Path

import numpy as np

from tests.conftest import spec_dict

BASE_GRID = {"omega": {"start": -0.1, "stop": 0.6, "num": 6}, "c1": [0.15, 0.3, 0.45, 0.6, 0.75], "h": [0.05],
             "gamma": [0.04], "branch": [1]}


def base_spec(store) -> dict:
    """12 cells, 1 x 1 x 1 x 5 x 6 points in 3 units of 2, 2 and 1 c1 values."""
    return spec_dict(store, **copy.deepcopy(BASE_GRID))


def grown_dict(store, add: dict) -> dict:
    """The base spec with ``add`` (axis -> values) merged in, written as a from-scratch spec would be."""
    from sweep.spec import parse_spec

    d = base_spec(store)
    axes = parse_spec(d).axes
    for axis, values in add.items():
        if axis == "branch":
            have = {int(b) for b in axes["branch"]} | set(values)
            d["grid"]["branch"] = [b for b in (1, -1) if b in have]
        else:
            d["grid"][axis] = sorted({float(v) for v in axes[axis]} | {float(v) for v in values})
    return d


def status_keys(path) -> set[str]:
    from sweep.storage import location

    return location(path).files("status")


def assert_same_atlas(grown_path, scratch_path) -> None:
    """Data variables and coordinates identical (values, dtypes, attributes), and the same commit markers."""
    import xarray as xr

    from sweep import store as st_store
    from sweep.plan import make_plan

    a = xr.open_zarr(os.fspath(grown_path) if isinstance(grown_path, Path) else grown_path).load()
    b = xr.open_zarr(os.fspath(scratch_path) if isinstance(scratch_path, Path) else scratch_path).load()
    xr.testing.assert_identical(a.drop_attrs(deep=False), b.drop_attrs(deep=False))
    assert status_keys(grown_path) == status_keys(scratch_path)
    spec_a, spec_b = st_store.read_spec(grown_path), st_store.read_spec(scratch_path)
    sa = st_store.scan(make_plan(spec_a), grown_path)
    sb = st_store.scan(make_plan(spec_b), scratch_path)
    np.testing.assert_array_equal(sa.states, sb.states)
    np.testing.assert_array_equal(sa.status, sb.status)
