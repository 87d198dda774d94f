"""Torn or deleted status chunks are found (by `sweep verify` and by `resume`) and their units recomputed."""

from __future__ import annotations

import pytest

import sweep
from sweep import store as st_store
from sweep.plan import make_plan
from sweep.spec import parse_spec
from tests.conftest import assert_atlas_equal, reference_atlas, run_sweep, write_spec

pytestmark = [pytest.mark.cluster, pytest.mark.slow]


def test_torn_and_deleted_status_chunks_are_recomputed(small_spec, tmp_path):
    path = write_spec(tmp_path / "spec.json", small_spec)
    store = small_spec["run"]["store"]
    assert run_sweep("run", str(path), "--workers", "2", "--dashboard", "none", "--no-progress").returncode == 0
    plan = make_plan(parse_spec(small_spec))
    torn, deleted, data_torn = plan.unit((0, 0, 0, 1)), plan.unit((1, 0, 0, 2)), plan.unit((1, 0, 0, 0))
    f = st_store.chunk_file(tmp_path / "atlas.zarr", "status", torn)
    f.write_bytes(f.read_bytes()[: len(f.read_bytes()) // 2])
    st_store.chunk_file(tmp_path / "atlas.zarr", "status", deleted).unlink()
    g = st_store.chunk_file(tmp_path / "atlas.zarr", "power", data_torn)
    g.write_bytes(g.read_bytes()[:5])

    check = run_sweep("verify", store)
    assert check.returncode == 1
    assert f"unit {torn.name}" in check.stdout and "status chunk does not decode" in check.stdout
    assert f"unit {data_torn.name}" in check.stdout and "`power` chunk does not decode" in check.stdout
    status = run_sweep("status", store)
    assert "4 done, 2 pending, 0 failed of 6 (1 torn status chunks)" in status.stdout

    repair = run_sweep("verify", store, "--repair")  # uncommits the unit with the torn data chunk
    assert repair.returncode == 0 and "uncommitted 2 unit(s)" in repair.stdout
    resumed = run_sweep("resume", store, "--workers", "2", "--dashboard", "none", "--no-progress")
    assert resumed.returncode == 0, resumed.stderr
    assert "3 of 6 units done, 3 to compute" in resumed.stderr
    assert run_sweep("verify", store).returncode == 0
    assert_atlas_equal(sweep.open_atlas(store).load(), reference_atlas(small_spec))


def test_resume_alone_finds_a_torn_status_chunk(small_spec, tmp_path):
    path = write_spec(tmp_path / "spec.json", small_spec)
    store = small_spec["run"]["store"]
    assert run_sweep("run", str(path), "--workers", "1", "--dashboard", "none", "--no-progress").returncode == 0
    plan = make_plan(parse_spec(small_spec))
    unit = plan.unit((1, 0, 0, 1))
    f = st_store.chunk_file(tmp_path / "atlas.zarr", "status", unit)
    f.write_bytes(b"\x28\xb5\x2f\xfd garbage")
    resumed = run_sweep("resume", store, "--workers", "1", "--dashboard", "none", "--no-progress")
    assert resumed.returncode == 0, resumed.stderr
    assert "found 1 torn status chunk(s)" in resumed.stderr and "done: 1 units computed" in resumed.stderr
    assert_atlas_equal(sweep.open_atlas(store).load(), reference_atlas(small_spec))
