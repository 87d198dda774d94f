"""The atlas store: template, region writes and commit markers, lock, spec check, torn chunks (no dask cluster)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import xarray as xr

from sweep import store as st_store
from sweep.errors import StoreError
from sweep.plan import DONE, FAILED, PENDING, Unit, make_plan
from sweep.spec import parse_spec, spec_hash
from tests.conftest import child_env
from workers import status as st
from workers.states import VARIABLES
from workers.unit import compute_unit


@pytest.fixture
def template(small_spec):
    spec = parse_spec(small_spec)
    path = Path(spec.run.store)
    lock = st_store.StoreLock(path).acquire()
    assert st_store.create_or_open(spec, path) is True
    yield spec, make_plan(spec), path, lock
    lock.release()


def _compute(spec, unit):
    ax = spec.axes
    return compute_unit(ax["omega"], ax["c1"][unit.c1_start:unit.c1_stop], unit.h, unit.gamma, unit.branch,
                        cells=spec.lattice.cells, c2=spec.lattice.c2)


def _chunk_files(path: Path, name: str) -> list[Path]:
    return sorted(p for p in (path / name).rglob("*") if p.is_file() and p.name != "zarr.json")


def test_template_is_lazy_with_one_dask_chunk_per_variable(small_spec):
    spec = parse_spec(small_spec)
    ds = st_store.template_dataset(spec)
    for name in VARIABLES:
        assert ds[name].data.npartitions == 1, name  # no per-chunk graph
        assert ds[name].encoding["chunks"] == make_plan(spec).chunks


def test_template_schema_attributes_and_no_data_chunks(template):
    spec, plan, path, _ = template
    ds = xr.open_zarr(path)
    assert tuple(ds["status"].dims) == ("branch", "gamma", "h", "c1", "omega")
    assert list(ds["branch"].values) == [1, -1]
    assert set(ds.data_vars) == set(VARIABLES)
    for name, dtype in VARIABLES.items():
        assert ds[name].dtype == np.dtype(dtype), name
        assert ds[name].attrs["long_name"] and ds[name].attrs["units"] == "1", name
        assert ds[name].encoding["chunks"] == plan.chunks, name
    assert ds["status"].attrs["flag_values"] == st.FLAG_VALUES
    assert ds["status"].attrs["flag_meanings"].split() == list(st.FLAGS)
    assert ds["status"].encoding["fill_value"] == st.NOT_COMPUTED
    for key in ("sweep_spec", "sweep_spec_hash", "sweep_version", "sweep_git_revision", "version_numpy",
                "version_scipy", "version_dask", "version_distributed", "version_zarr", "version_xarray", "host",
                "created", "updated", "lattice_cells", "solver_method"):
        assert key in ds.attrs, key
    assert ds.attrs["sweep_spec_hash"] == spec_hash(spec)
    assert parse_spec(json.loads(ds.attrs["sweep_spec"])) == spec
    assert (ds["status"].values == st.NOT_COMPUTED).all()
    assert np.isnan(ds["power"].values).all()
    for name in VARIABLES:  # the template holds metadata only: not a single data chunk
        assert _chunk_files(path, name) == [], name


def test_unit_write_commits_with_status_last_and_stores_all_nan_chunks(template):
    spec, plan, path, lock = template
    unit = plan.unit((0, 0, 0, 0))
    arrays = _compute(spec, unit)
    st_store.write_unit(path, unit, arrays, lock.run_id)
    ds = xr.open_zarr(path)
    for name in VARIABLES:
        np.testing.assert_array_equal(ds[name].values[unit.selection][0, 0, 0], arrays[name])
    scan = st_store.scan(plan, path)
    assert scan.states[0, 0, 0, 0] == DONE and scan.count(DONE) == 1
    # a unit of only failed points: all float chunks are NaN and must still be on disk
    failed = plan.unit((1, 0, 0, 2))
    st_store.write_failed(path, failed, lock.run_id)
    for name in VARIABLES:
        assert st_store.chunk_file(path, name, failed).exists(), name
    assert st_store.scan(plan, path).states[1, 0, 0, 2] == FAILED
    assert st_store.verify(plan, path) == []


def test_unit_chunks_are_the_bytes_xarray_writes(template, tmp_path):
    """The unit writer (zarr's asynchronous API, all variables at once) against an independent path: xarray's
    ``to_zarr(region=...)`` of the same arrays into a second template. Every chunk file must be identical."""
    spec, plan, path, lock = template
    other = tmp_path / "by-xarray.zarr"
    st_store.create_template(spec.with_store(os.fspath(other)), other, plan)
    import zarr

    # a global zarr setting, restored on the way out (tests after this one must not see it)
    with zarr.config.set({"array.write_empty_chunks": True}):
        for index in ((0, 0, 0, 0), (1, 0, 0, 2)):
            unit = plan.unit(index)
            arrays = _compute(spec, unit)
            if index[0] == 1:  # and a failed unit: all-NaN float chunks
                arrays = st_store.failed_arrays(arrays["status"].shape)
            st_store.write_unit(path, unit, arrays, lock.run_id)
            ds = xr.Dataset({name: (st_store.DIMS, np.asarray(arrays[name], dtype=dtype)[None, None, None])
                             for name, dtype in VARIABLES.items()})
            ds.to_zarr(os.fspath(other), region=unit.region, mode="r+", consolidated=True, zarr_format=3)
            for name in VARIABLES:
                ours, theirs = st_store.chunk_file(path, name, unit), st_store.chunk_file(other, name, unit)
                assert ours.read_bytes() == theirs.read_bytes(), (index, name)
    a, b = xr.open_zarr(path), xr.open_zarr(other)
    xr.testing.assert_identical(a.drop_attrs(), b.drop_attrs())


def test_region_must_be_exactly_one_chunk(template):
    spec, plan, path, lock = template
    good = plan.unit((0, 0, 0, 1))
    arrays = _compute(spec, good)
    shifted = Unit(good.index, good.branch, good.gamma, good.h, 1, 3)  # straddles two chunks
    with pytest.raises(StoreError, match="not exactly one chunk"):
        st_store.write_unit(path, shifted, arrays, lock.run_id)
    half = Unit(good.index, good.branch, good.gamma, good.h, 2, 3)  # part of a chunk
    with pytest.raises(StoreError, match="not exactly one chunk"):
        st_store.write_unit(path, half, {k: v[:1] for k, v in arrays.items() if k != "compute_seconds"},
                            lock.run_id)
    assert _chunk_files(path, "status") == []


def test_a_task_of_a_run_that_lost_the_lock_does_not_commit(template):
    spec, plan, path, lock = template
    unit = plan.unit((0, 0, 0, 0))
    with pytest.raises(StoreError, match="no longer holds the lock"):
        st_store.write_unit(path, unit, _compute(spec, unit), run_id="another-run")
    assert st_store.scan(plan, path).states[0, 0, 0, 0] == PENDING


def test_second_lock_is_refused_and_a_stale_one_is_replaced(template):
    spec, plan, path, lock = template
    with pytest.raises(StoreError, match="being written by another run.*two runs never write one store"):
        st_store.StoreLock(path).acquire()
    # a lock left by a process that no longer exists
    proc = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    dead = int(proc.stdout)
    info = json.loads((path / st_store.LOCK_NAME).read_text())
    info.update(pid=dead, run_id="dead-run")
    (path / st_store.LOCK_NAME).write_text(json.dumps(info))
    assert "no longer exists" in st_store.stale_reason(info)
    new = st_store.StoreLock(path).acquire()
    assert "stale lock" in new.notice and str(dead) in new.notice
    new.release()
    assert not (path / st_store.LOCK_NAME).exists()


def test_reopen_with_another_spec_is_refused_naming_the_field(template, small_spec):
    spec, plan, path, lock = template
    other = parse_spec({**small_spec, "lattice": {**small_spec["lattice"], "cells": 14}})
    with pytest.raises(StoreError, match=r"another spec \(lattice.cells: 12 -> 14\)"):
        st_store.create_or_open(other, path)
    moved = spec.with_run(retries=7)  # run-only settings are not the atlas
    assert st_store.create_or_open(moved, path) is False


def test_partial_files_are_removed_and_torn_status_chunks_are_found(template):
    spec, plan, path, lock = template
    units = [plan.unit((0, 0, 0, i)) for i in range(3)]
    for u in units:
        st_store.write_unit(path, u, _compute(spec, u), lock.run_id)
    partial = st_store.chunk_file(path, "power", units[0]).with_suffix(".0123abcd.partial")
    partial.write_bytes(b"half a chunk")
    assert st_store.remove_partials(path) == 1 and not partial.exists()
    torn = st_store.chunk_file(path, "status", units[1])
    torn.write_bytes(torn.read_bytes()[:7])  # a truncated chunk (as a non-atomic writer would leave)
    st_store.chunk_file(path, "status", units[2]).unlink()  # a deleted one
    scan = st_store.scan(plan, path)
    assert [u.name for u in scan.torn] == [units[1].name]
    assert scan.states[0, 0, 0, 0] == DONE and scan.states[0, 0, 0, 1] == PENDING
    assert scan.states[0, 0, 0, 2] == PENDING
    problems = st_store.verify(plan, path)
    assert [u.name for u, _ in problems] == [units[1].name]
    # a torn data chunk under a good status: verify finds it too
    data = st_store.chunk_file(path, "residual", units[0])
    data.write_bytes(b"\x00garbage")
    assert any("`residual`" in what for u, what in st_store.verify(plan, path) if u.name == units[0].name)


def test_file_url_is_opened_as_a_plain_path(tmp_path):
    assert st_store.store_path(f"file://{tmp_path}/a.zarr") == tmp_path / "a.zarr"
    # any other URL stays a URL (opened through fsspec: tests/test_campaign_s3.py)
    assert st_store.store_path("memory://bucket/a.zarr/") == "memory://bucket/a.zarr"


def test_xarray_opens_the_atlas_without_this_package(template):
    spec, plan, path, lock = template
    unit = plan.unit((1, 0, 0, 1))
    st_store.write_unit(path, unit, _compute(spec, unit), lock.run_id)
    code = (
        "import sys\n"
        "sys.modules['sweep'] = None; sys.modules['workers'] = None\n"  # importing them would fail
        "import xarray as xr\n"
        f"ds = xr.open_zarr({os.fspath(path)!r}).load()\n"
        "print(int((ds.status.values == 1).sum()), ds.power.dtype, ds.status.dtype, list(ds.dims))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=child_env())
    assert out.returncode == 0, out.stderr
    n_ok = int((_compute(spec, unit)["status"] == st.OK).sum())
    assert out.stdout.split()[0] == str(n_ok)
    assert "float64 int8" in out.stdout and "['branch', 'gamma', 'h', 'c1', 'omega']" in out.stdout


def test_a_directory_that_is_not_an_atlas_is_never_written(tmp_path, small_spec):
    import zarr

    spec = parse_spec(small_spec)
    other = tmp_path / "notes"
    other.mkdir()
    (other / "thesis.tex").write_text("keep me")
    with st_store.StoreLock(other), pytest.raises(StoreError, match="not a sweep atlas"):
        st_store.create_or_open(spec.with_store(os.fspath(other)), other)
    assert (other / "thesis.tex").read_text() == "keep me"
    foreign = tmp_path / "foreign.zarr"
    zarr.open_group(os.fspath(foreign), mode="w").create_array("x", shape=(3,), dtype="f8")
    with st_store.StoreLock(foreign), pytest.raises(StoreError, match="not a sweep atlas"):
        st_store.create_or_open(spec.with_store(os.fspath(foreign)), foreign)
    assert (foreign / "x" / "zarr.json").exists()


def test_an_interrupted_template_is_rebuilt(template):
    spec, plan, path, lock = template
    import zarr

    group = zarr.open_group(os.fspath(path), mode="r+")
    del group.attrs["sweep_template"]  # as if the driver died before finishing the template
    (path / "power" / "zarr.json").unlink()
    assert st_store.create_or_open(spec, path) is True
    assert xr.open_zarr(path)["power"].shape == plan.shape


# The on-disk contract users' xarray code depends on (DESIGN.md): change it only on purpose.
GOLDEN_SCHEMA = {
    "dims": ["branch", "gamma", "h", "c1", "omega"],
    "coords": {"branch": "int8", "gamma": "float64", "h": "float64", "c1": "float64", "omega": "float64"},
    "variables": {"max_re_lambda": "float64", "leading_imag": "float64", "power": "float64",
                  "power_paper": "float64", "edge_amplitude": "float64", "localization": "float64",
                  "mode_localization": "float64", "mode_localization_right": "float64",
                  "newton_iterations": "int32", "residual": "float64", "status": "int8",
                  "spectrum_audit": "float64", "verdict": "int8", "max_re_lambda_large": "float64",
                  "cells_large": "int32"},
    "flag_values": [0, 1, 2, 3, 4, 5, 6, 7, 8],
    "flag_meanings": "not_computed ok below_onset no_phase_locked_state not_topological not_converged "
                     "branch_ended failed edge_modes_hybridized",
    # the verdict codes other tools read (the boundary tracer among them): pinned
    "verdict_flag_values": [0, 1, 2, 3, 4, 5],
    "verdict_flag_meanings": "not_computed stable unstable finite_size unresolved no_state",
    "verdict_attrs": ["stability_tolerance", "verdict_factors", "verdict_cells", "verdict_converged_rtol",
                      "verdict_finite_size_ratio", "verdict_unstable_ratio"],
}


def test_the_atlas_schema_is_pinned(template):
    spec, plan, path, _ = template
    ds = xr.open_zarr(path)
    assert list(ds["status"].dims) == GOLDEN_SCHEMA["dims"]
    assert {k: str(v.dtype) for k, v in ds.coords.items()} == GOLDEN_SCHEMA["coords"]
    assert {k: str(v.dtype) for k, v in ds.data_vars.items()} == GOLDEN_SCHEMA["variables"]
    for name in ds.data_vars:
        assert list(ds[name].dims) == GOLDEN_SCHEMA["dims"], name
    assert ds["status"].attrs["flag_values"] == GOLDEN_SCHEMA["flag_values"]
    assert ds["status"].attrs["flag_meanings"] == GOLDEN_SCHEMA["flag_meanings"]
    assert ds["verdict"].attrs["flag_values"] == GOLDEN_SCHEMA["verdict_flag_values"]
    assert ds["verdict"].attrs["flag_meanings"] == GOLDEN_SCHEMA["verdict_flag_meanings"]
    assert json.loads((path / "verdict" / "zarr.json").read_text())["fill_value"] == 0  # not computed
    for key in GOLDEN_SCHEMA["verdict_attrs"]:
        assert key in ds.attrs, key
    assert ds.attrs["verdict_cells"] == [spec.lattice.cells * f for f in (1, *spec.verdict.factors)]
    zarr_format = json.loads((path / "zarr.json").read_text())["zarr_format"]
    assert zarr_format == 3


def test_a_lock_of_another_pid_namespace_is_not_judged_by_our_pids(template):
    """The same host name in another container: a pid that does not exist here says nothing."""
    spec, plan, path, lock = template
    info = json.loads((path / st_store.LOCK_NAME).read_text())
    info.update(pid=2**22 + 17, run_id="container-run", pid_namespace="pid:[1]")
    (path / st_store.LOCK_NAME).write_text(json.dumps(info))
    assert st_store.stale_reason(info) is None
    with pytest.raises(StoreError, match="another host \\(or container\\).*--break-lock"):
        st_store.StoreLock(path).acquire()
    broken = st_store.StoreLock(path, break_lock=True).acquire()
    assert "broken on request" in broken.notice
    broken.release()


def test_a_store_being_made_by_a_live_run_is_named_locked_not_a_non_atlas(tmp_path):
    """Between the run's lock and its template's attributes a store has a zarr.json and no spec: `sweep resume`
    (and status, show) must say that another run is writing it, not that it is no sweep atlas."""
    import zarr

    from sweep import store as st
    from sweep.errors import StoreError

    path = tmp_path / "atlas.zarr"
    zarr.open_group(str(path), mode="w")
    with pytest.raises(StoreError, match="is not a sweep atlas"):
        st.read_spec(path)
    lock = st.StoreLock(path).acquire()
    try:
        with pytest.raises(StoreError, match="being written by another run"):
            st.read_spec(path)
    finally:
        lock.release()


def test_an_atlas_of_the_former_default_spectrum_names_the_fix(tmp_path, small_spec):
    # a store made when a spec without `[solver] spectrum` meant "dense": the same spec file now means the
    # certified path, another atlas; the refusal says so and how to continue it, and writes nothing
    from sweep.spec import DEFAULT_SPECTRUM, FORMER_DEFAULT_SPECTRUM

    old = parse_spec({**small_spec, "solver": {"spectrum": FORMER_DEFAULT_SPECTRUM}})
    path = tmp_path / "old.zarr"
    assert st_store.create_or_open(old, path) is True
    before = sorted(p.relative_to(path) for p in path.rglob("*"))
    now = parse_spec(small_spec).with_store(os.fspath(path))
    assert now.solver.spectrum == DEFAULT_SPECTRUM
    with pytest.raises(StoreError) as err:
        st_store.create_or_open(now, path)
    msg = str(err.value)
    assert "\n" not in msg
    assert f'solver.spectrum: "dense" -> "{DEFAULT_SPECTRUM}"' in msg
    assert "name spectrum = 'dense'" in msg and "sweep resume" in msg
    assert sorted(p.relative_to(path) for p in path.rglob("*")) == before
    # another change of spectrum gets no such hint: it is not the former default's atlas
    other = parse_spec({**small_spec, "solver": {"spectrum": "tridiagonal"}}).with_store(os.fspath(path))
    with pytest.raises(StoreError) as err:
        st_store.create_or_open(other, path)
    assert "former default" not in str(err.value)
    assert st_store.create_or_open(old.with_store(os.fspath(path)), path) is False  # the old spec continues it
