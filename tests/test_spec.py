"""The campaign spec: round trips, hash, size estimate, and malformed specs refused at the boundary."""

from __future__ import annotations

import copy
import hashlib
import json
import math
import tomllib
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st_h

from sweep import cli
from sweep.errors import SpecError
from sweep.plan import make_plan
from sweep.spec import canonical_json, check_size, estimate_size, load_spec, parse_spec, spec_hash
from tests.conftest import SMALL_SPEC, run_sweep, write_spec

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "quick.toml"


def test_example_toml_round_trips_through_json():
    spec = load_spec(EXAMPLE)
    again = parse_spec(json.loads(canonical_json(spec)))
    assert again == spec
    assert canonical_json(again) == canonical_json(spec)
    assert spec_hash(again) == spec_hash(spec)
    raw = tomllib.loads(EXAMPLE.read_text())
    assert spec.grid.branch == (1, -1) and raw["grid"]["branch"] == "both"
    assert spec.shape == (2, 1, 1, 6, 15)


def test_toml_and_json_give_the_same_spec(tmp_path):
    spec = load_spec(EXAMPLE)
    j = tmp_path / "quick.json"
    j.write_text(json.dumps(spec.to_json_dict()))
    assert load_spec(j) == spec


def test_hash_covers_the_atlas_not_the_run_settings():
    base = parse_spec(SMALL_SPEC)
    d = copy.deepcopy(SMALL_SPEC)
    d["run"].update(store="elsewhere.zarr", retries=5, max_points=10**6)
    assert spec_hash(parse_spec(d)) == spec_hash(base)
    for section, key, value in [("lattice", "cells", 13), ("grid", "h", [0.06]), ("solver", "tol", 1e-9),
                                ("solver", "spectrum", "structured"), ("solver", "audit_fraction", 0.5),
                                ("run", "c1_per_unit", 1), ("verdict", "factors", [2]),
                                ("verdict", "finite_size_ratio", 0.7)]:
        d = copy.deepcopy(SMALL_SPEC)
        d.setdefault(section, {})[key] = value
        assert spec_hash(parse_spec(d)) != spec_hash(base), key
    assert spec_hash(base) == hashlib.sha256(canonical_json(base, atlas_only=True).encode()).hexdigest()


def test_list_and_range_axes():
    d = copy.deepcopy(SMALL_SPEC)
    d["grid"]["omega"] = [0.1, 0.2, 0.4]
    d["grid"]["branch"] = -1
    s = parse_spec(d)
    assert list(s.axes["omega"]) == [0.1, 0.2, 0.4]
    assert list(s.axes["branch"]) == [-1]
    assert s.axes["c1"][0] == 0.15 and s.axes["c1"][-1] == 0.75 and len(s.axes["c1"]) == 5


def test_size_estimate_and_limit():
    s = parse_spec(SMALL_SPEC)
    est = estimate_size(s)
    assert est.points == 2 * 5 * 8 and est.units == 2 * 3
    assert est.bytes >= est.points * 69
    d = copy.deepcopy(SMALL_SPEC)
    d["run"]["max_points"] = 79
    with pytest.raises(SpecError, match=r"80 points in 6 units.*max_points"):
        check_size(parse_spec(d))


def test_a_huge_range_is_refused_by_its_size_without_building_it():
    # found by schemathesis: {start, stop, num = 10^17} once built the array while validating (MemoryError).
    # "Without building it" is measured in bytes, not seconds: a clock bound fails on a loaded machine.
    import tracemalloc

    d = copy.deepcopy(SMALL_SPEC)
    d["grid"]["c1"] = {"start": 0.1, "stop": 0.9, "num": 10**17}
    d["grid"]["gamma"] = {"start": 0.0, "stop": 1.0, "num": 10**17}
    tracemalloc.start()
    try:
        s = parse_spec(d)
        assert s.shape[3] == 10**17 and s.shape[1] == 10**17
        with pytest.raises(SpecError, match="max_points"):
            check_size(s)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 4 * 2**20, f"{peak} bytes allocated while validating"  # an axis of even 10^6 points is 8 MB
    d["grid"]["c1"] = {"start": -0.1, "stop": 0.9, "num": 10**17}
    with pytest.raises(SpecError, match=r"grid\.c1.*> 0"):
        parse_spec(d)


def _set(d: dict, dotted: str, value):
    d = copy.deepcopy(d)
    keys = dotted.split(".")
    t = d
    for k in keys[:-1]:
        t = t[k]
    t[keys[-1]] = value
    return d


def _del(d: dict, dotted: str):
    d = copy.deepcopy(d)
    keys = dotted.split(".")
    t = d
    for k in keys[:-1]:
        t = t[k]
    del t[keys[-1]]
    return d


NAN = math.nan
MALFORMED = [
    # (id, spec, the field the message must name)
    ("cells-string", _set(SMALL_SPEC, "lattice.cells", "12"), "lattice.cells"),
    ("cells-float", _set(SMALL_SPEC, "lattice.cells", 12.5), "lattice.cells"),
    ("cells-negative", _set(SMALL_SPEC, "lattice.cells", -4), "lattice.cells"),
    ("c2-nan", _set(SMALL_SPEC, "lattice.c2", NAN), "lattice.c2"),
    ("boundary-unknown", _set(SMALL_SPEC, "lattice.boundary", "periodic"), "lattice.boundary"),
    ("c1-zero", _set(SMALL_SPEC, "grid.c1", [0.0, 0.5]), "grid.c1"),
    ("c1-negative-start", _set(SMALL_SPEC, "grid.c1", {"start": -0.1, "stop": 0.5, "num": 4}), "grid.c1"),
    ("omega-empty", _set(SMALL_SPEC, "grid.omega", []), "grid.omega"),
    ("omega-not-increasing", _set(SMALL_SPEC, "grid.omega", [0.1, 0.3, 0.2]), "grid.omega"),
    ("omega-repeated", _set(SMALL_SPEC, "grid.omega", [0.1, 0.1]), "grid.omega"),
    ("omega-num-zero", _set(SMALL_SPEC, "grid.omega", {"start": 0, "stop": 1, "num": 0}), "grid.omega.num"),
    ("omega-stop-below-start", _set(SMALL_SPEC, "grid.omega", {"start": 1, "stop": 0, "num": 3}), "grid.omega"),
    ("omega-nan", _set(SMALL_SPEC, "grid.omega", [0.1, NAN]), "grid.omega"),
    ("h-nan-start", _set(SMALL_SPEC, "grid.h", {"start": NAN, "stop": 0.1, "num": 2}), "grid.h.start"),
    ("gamma-negative", _set(SMALL_SPEC, "grid.gamma", [-0.01]), "grid.gamma"),
    ("h-string", _set(SMALL_SPEC, "grid.h", "0.05"), "grid.h"),
    ("branch-two", _set(SMALL_SPEC, "grid.branch", [1, 2]), "grid.branch"),
    ("branch-repeated", _set(SMALL_SPEC, "grid.branch", [1, 1]), "grid.branch"),
    ("unknown-key", _set(SMALL_SPEC, "grid.nu", [0.1]), "grid.nu"),
    ("unknown-section", _set(SMALL_SPEC, "plots", {"x": 1}), "plots"),
    ("missing-grid-axis", _del(SMALL_SPEC, "grid.c1"), "grid.c1"),
    ("method-unknown", _set(SMALL_SPEC, "solver.method", "fsolve"), "solver.method"),
    ("tol-negative", _set(SMALL_SPEC, "solver.tol", -1e-10), "solver.tol"),
    ("max-iter-bool", _set(SMALL_SPEC, "solver.max_iter", True), "solver.max_iter"),
    ("c1-per-unit-zero", _set(SMALL_SPEC, "run.c1_per_unit", 0), "run.c1_per_unit"),
    ("chunking-impossible", _set(SMALL_SPEC, "run.c1_per_unit", 6), "run.c1_per_unit"),
    ("over-size-limit", _set(SMALL_SPEC, "run.max_points", 10), "run.max_points"),
    ("verdict-factor-one", {**SMALL_SPEC, "verdict": {"factors": [1, 2]}}, "verdict.factors"),
    ("verdict-factors-decreasing", {**SMALL_SPEC, "verdict": {"factors": [4, 2]}}, "verdict.factors"),
    ("verdict-factor-float", {**SMALL_SPEC, "verdict": {"factors": [2.5]}}, "verdict.factors"),
    ("verdict-ratio-above-one", {**SMALL_SPEC, "verdict": {"finite_size_ratio": 1.5}}, "verdict.finite_size_ratio"),
    ("verdict-unknown-key", {**SMALL_SPEC, "verdict": {"cells": [100]}}, "verdict.cells"),
]


@pytest.mark.parametrize("name,spec,field", MALFORMED, ids=[m[0] for m in MALFORMED])
def test_malformed_spec_exits_2_with_one_line_and_writes_nothing(tmp_path, capsys, name, spec, field):
    spec = _set(spec, "run.store", str(tmp_path / "atlas.zarr")) if "run" in spec else spec
    path = write_spec(tmp_path / "spec.json", spec)
    before = sorted(p.name for p in tmp_path.iterdir())
    code = cli.main(["run", str(path), "--no-progress"])
    err = capsys.readouterr().err
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert f"`{field}`" in lines[0], lines[0]
    assert sorted(p.name for p in tmp_path.iterdir()) == before  # no store created
    assert not (tmp_path / "atlas.zarr").exists()


def test_malformed_toml_syntax(tmp_path, capsys):
    path = tmp_path / "spec.toml"
    path.write_text("[grid\nomega = 1\n")
    assert cli.main(["run", str(path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not valid TOML" in err[0]


def test_bad_spec_does_not_touch_an_existing_store(tmp_path, small_spec):
    from sweep.store import StoreLock, create_or_open

    good = parse_spec(small_spec)
    store = Path(good.run.store)
    with StoreLock(store):
        create_or_open(good, store)
    snapshot = {p: p.read_bytes() for p in store.rglob("*") if p.is_file()}
    bad = _set(small_spec, "grid.c1", [0.5, 0.4])
    proc = run_sweep("run", str(write_spec(tmp_path / "bad.json", bad)))
    assert proc.returncode == 2, proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1 and "`grid.c1`" in proc.stderr
    assert {p: p.read_bytes() for p in store.rglob("*") if p.is_file()} == snapshot


_finite = dict(allow_nan=False, allow_infinity=False)


@st_h.composite
def _axis(draw, low=-1.0, high=1.0):
    if draw(st_h.booleans()):
        values = draw(st_h.lists(st_h.floats(low, high, **_finite), min_size=1, max_size=6, unique=True))
        return sorted(values)
    start = draw(st_h.floats(low, high / 2, **_finite))
    num = draw(st_h.integers(1, 50))
    stop = start if num == 1 else draw(st_h.floats(start + 1e-3, high, **_finite))
    return {"start": start, "stop": stop, "num": num}


@settings(max_examples=60, deadline=None)
@given(omega=_axis(), c1=_axis(0.01, 2.0), h=_axis(), gamma=_axis(0.0, 0.5),
       branch=st_h.sampled_from([1, -1, "both", [-1, 1]]), cells=st_h.integers(2, 200))
def test_valid_specs_round_trip_through_json_with_a_stable_hash(omega, c1, h, gamma, branch, cells):
    d = {"lattice": {"cells": cells}, "grid": {"omega": omega, "c1": c1, "h": h, "gamma": gamma, "branch": branch},
         "run": {"c1_per_unit": 1}}
    spec = parse_spec(d)
    again = parse_spec(json.loads(canonical_json(spec)))
    assert again == spec and spec_hash(again) == spec_hash(spec)
    assert spec.shape[3] == len(spec.axes["c1"]) and (spec.axes["c1"] > 0).all()


def _without_chunking(**grid) -> dict:
    d = copy.deepcopy(SMALL_SPEC)
    del d["run"]["c1_per_unit"]
    d["grid"].update(grid)
    return d


@pytest.mark.parametrize("c1", [[0.5], [0.2, 0.5], {"start": 0.1, "stop": 0.7, "num": 7}])
def test_a_short_c1_axis_without_c1_per_unit_is_one_unit_along_c1(c1):
    # issue 16 item 4: `c1 = [0.5]` with no `run.c1_per_unit` was refused ("a unit of 8 c1 values ...")
    spec = parse_spec(_without_chunking(c1=c1))
    n_c1 = len(spec.axes["c1"])
    assert n_c1 < 8 and spec.run.c1_per_unit == n_c1
    nb, ng, nh = spec.shape[:3]
    assert estimate_size(spec).units == nb * ng * nh  # one unit per (branch, gamma, h)
    again = parse_spec(json.loads(canonical_json(spec)))  # the resolved value is written out: same spec, same hash
    assert again == spec and spec_hash(again) == spec_hash(spec)


@pytest.mark.parametrize("n_c1", [8, 9, 20])
def test_a_long_c1_axis_without_c1_per_unit_keeps_8_and_its_hash(n_c1):
    # the default of specs that already worked is unchanged, so is their hash (stores made before stay valid)
    c1 = {"start": 0.1, "stop": 0.9, "num": n_c1}
    explicit = copy.deepcopy(_without_chunking(c1=c1))
    explicit["run"]["c1_per_unit"] = 8
    left_out = parse_spec(_without_chunking(c1=c1))
    assert left_out.run.c1_per_unit == 8
    assert spec_hash(left_out) == spec_hash(parse_spec(explicit))
    assert estimate_size(left_out).units == 2 * math.ceil(n_c1 / 8)


def test_an_explicit_c1_per_unit_over_the_axis_is_still_refused():
    d = _without_chunking(c1=[0.5])
    d["run"]["c1_per_unit"] = 8
    with pytest.raises(SpecError, match=r"`run.c1_per_unit`.*8 c1 values.*1 values \(allowed: 1 to 1\)"):
        parse_spec(d)


@settings(max_examples=60, deadline=None)
@given(c1=_axis(0.01, 2.0), omega=_axis())
def test_the_default_chunking_fits_every_valid_grid(c1, omega):
    d = {"grid": {"omega": omega, "c1": c1, "h": [0.05], "gamma": [0.0]}}
    spec = parse_spec(d)  # no SpecError for any valid grid
    n_c1 = len(spec.axes["c1"])
    assert spec.run.c1_per_unit == min(8, n_c1)
    units = list(make_plan(spec).units())
    covered = sorted(i for u in units for i in range(u.c1_start, u.c1_stop))
    assert covered == sorted(list(range(n_c1)) * len(spec.grid.branch))  # every c1 index in exactly one unit per branch


@pytest.mark.cluster
def test_a_one_value_c1_spec_without_c1_per_unit_runs_to_the_reference_atlas(tmp_path):
    import xarray as xr

    from tests.conftest import assert_atlas_equal, reference_atlas

    d = _without_chunking(c1=[0.5], omega={"start": -0.1, "stop": 0.6, "num": 6})
    d["run"]["store"] = str(tmp_path / "atlas.zarr")
    proc = run_sweep("run", str(write_spec(tmp_path / "spec.json", d)), "--workers", "1", "--no-progress")
    assert proc.returncode == 0, proc.stderr
    ds = xr.open_zarr(tmp_path / "atlas.zarr")
    assert dict(ds.sizes) == {"branch": 2, "gamma": 1, "h": 1, "c1": 1, "omega": 6}
    assert_atlas_equal(ds.load(), reference_atlas(d))


def test_importing_sweep_does_not_import_dask_zarr_or_xarray():
    import subprocess
    import sys

    code = ("import sys, sweep, sweep.spec, sweep.plan\n"
            "heavy = [m for m in ('dask', 'distributed', 'zarr', 'xarray') if m in sys.modules]\n"
            "assert not heavy, heavy\n"
            "assert callable(sweep.run) and callable(sweep.resume) and callable(sweep.open_atlas)\n")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr


def test_bytes_per_point_is_the_sum_over_the_atlas_variables():
    import numpy as np

    from sweep.spec import BYTES_PER_POINT
    from workers.states import VARIABLES

    assert BYTES_PER_POINT == sum(np.dtype(dtype).itemsize for dtype in VARIABLES.values())


def test_a_spec_that_names_no_spectrum_gets_the_certified_one_and_dense_keeps_its_hash():
    # the default is the O(M^2) certified path (docs/spectra.md, "The default"); a spec naming "dense" keeps
    # the hash it had when "dense" was the default, so its atlases stay continuable by it
    from sweep.spec import DEFAULT_SPECTRUM, FORMER_DEFAULT_SPECTRUM

    left_out = parse_spec(copy.deepcopy(SMALL_SPEC))
    assert "spectrum" not in SMALL_SPEC.get("solver", {})
    assert left_out.solver.spectrum == DEFAULT_SPECTRUM == "tridiagonal-warm"
    named = copy.deepcopy(SMALL_SPEC)
    named.setdefault("solver", {})["spectrum"] = DEFAULT_SPECTRUM
    assert spec_hash(parse_spec(named)) == spec_hash(left_out)
    named["solver"]["spectrum"] = FORMER_DEFAULT_SPECTRUM
    dense = parse_spec(named)
    assert spec_hash(dense) != spec_hash(left_out)
    # the hash of a spec naming "dense" is the SHA-256 of its canonical JSON, which holds "spectrum": "dense"
    # exactly as every spec's did before the default changed
    assert '"spectrum":"dense"' in canonical_json(dense, atlas_only=True)
    assert spec_hash(dense) == hashlib.sha256(canonical_json(dense, atlas_only=True).encode()).hexdigest()
