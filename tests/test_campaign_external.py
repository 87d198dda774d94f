"""The same campaign against real `dask scheduler` and `dask worker` processes on 127.0.0.1."""

from __future__ import annotations

import pytest

import sweep
from tests.conftest import assert_atlas_equal, reference_atlas, run_sweep, write_spec
from workers import status as st

pytestmark = pytest.mark.cluster


@pytest.mark.slow  # an external scheduler and workers: about a minute
def test_run_on_an_external_scheduler(dask_processes, small_spec, tmp_path):
    # a relative store is relative to the driver's working directory, which the workers do not share
    small_spec["run"]["store"] = "atlas.zarr"
    driver_dir = tmp_path / "driver"
    driver_dir.mkdir()
    path = write_spec(tmp_path / "spec.json", small_spec)
    proc = run_sweep("run", str(path), "--scheduler", dask_processes, "--no-progress", cwd=driver_dir)
    assert proc.returncode == 0, proc.stderr
    assert "done: 6 units computed, 0 failed, 80 points" in proc.stderr
    small_spec["run"]["store"] = str(driver_dir / "atlas.zarr")
    assert not (tmp_path / "atlas.zarr").exists()  # the workers' working directory
    ds = sweep.open_atlas(small_spec["run"]["store"]).load()
    assert (ds.status.values != st.NOT_COMPUTED).all()
    assert_atlas_equal(ds, reference_atlas(small_spec))
    # the cluster outlives the campaign: a second run on it finds nothing to do
    again = run_sweep("resume", small_spec["run"]["store"], "--scheduler", dask_processes, "--no-progress")
    assert again.returncode == 0 and "nothing to compute" in again.stderr


def test_unreachable_scheduler_is_a_clear_error():
    from sweep.errors import ClusterError
    from sweep.runner import _connect
    from tests.ports import refused_port

    with refused_port() as port, pytest.raises(ClusterError, match="could not reach the dask scheduler"):
        _connect(f"tcp://127.0.0.1:{port}", timeout=2)
