"""``sweep validate`` on an atlas in object storage (a real S3-compatible server, moto, on 127.0.0.1).

The atlas is computed into ``s3://BUCKET/...`` (``run_campaign``) and copied down, object for object, to a local
path. ``sweep validate`` on both gives the same ``validation`` group (to 1e-12 relative, the timings aside: the
same numerics on the same inputs). A second ``sweep validate`` of the S3 atlas rewrites no object of the group;
one run after two commit markers were deleted (what a driver killed between a unit's figures and its commit
leaves) recomputes exactly those two units and ends equal to the local group again. Every command runs on one
LocalCluster (processes; started after the moto fixture, so its workers have the S3 settings in their environment)
through ``--scheduler``: no cluster start per command.
"""

from __future__ import annotations

import json
import re

import numpy as np
import pytest
import xarray as xr

from tests.conftest import assert_validation_equal, importorskip_unless_ci, run_sweep

pytestmark = [pytest.mark.cluster, pytest.mark.slow]

importorskip_unless_ci("s3fs")
importorskip_unless_ci("moto")

from tests.test_campaign_s3 import BUCKET, s3  # noqa: E402,F401,F811  (the moto server fixture)

SPEC = {"lattice": {"cells": 10}, "grid": {"omega": [0.25, 0.3, 0.37], "c1": [0.5, 0.6], "h": [0.05],
                                           "gamma": [0.04], "branch": [1, -1]}}
# 4 units (both branches in the sample), short chains: T = 4 at eps = 0.05 is t = 3200 on 19 sites
ARGS = ["--size", "4", "--seed", "1", "--T", "4", "--eps", "0.05", "--series", "21"]
RTOL = 1e-12


def _group_objects(fs, prefix: str) -> dict[str, str]:
    """Every object of the validation group: key (relative) -> ETag (the MD5 of its bytes on this server)."""
    fs.invalidate_cache()
    base = f"{prefix}/validation/"
    return {p[len(base):]: info["ETag"] for p, info in fs.find(f"{prefix}/validation", detail=True).items()}


def _units_line(stderr: str) -> tuple[int, int]:
    found = re.search(r"= (\d+) units; (\d+) done, (\d+) to run", stderr)
    assert found, stderr
    return int(found.group(2)), int(found.group(3))


def _assert_same_group(remote: xr.Dataset, local: xr.Dataset) -> None:
    assert_validation_equal(remote, local, rtol=RTOL, coords=True)
    assert remote.attrs == local.attrs


@pytest.fixture
def cluster(s3):  # noqa: F811  (after the moto fixture: the workers inherit its settings)
    from distributed import Client, LocalCluster

    from sweep.runner import BLAS_ENV

    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0",
                      env=dict(BLAS_ENV)) as c, Client(c) as client:
        yield client, c.scheduler_address


def test_validate_on_s3_equals_a_local_copy_and_resumes(s3, cluster, tmp_path):  # noqa: F811
    from sweep import store as st_store
    from sweep.runner import run_campaign

    client, address = cluster
    url = f"s3://{BUCKET}/validated.zarr"
    prefix = f"{BUCKET}/validated.zarr"
    spec = json.loads(json.dumps(SPEC))
    spec["run"] = {"store": url}
    made = run_campaign(spec, client=client, progress=False, say=None)
    assert made.units_computed == 2 and made.units_failed == 0
    local = tmp_path / "local.zarr"
    s3.invalidate_cache()
    s3.get(prefix, str(local), recursive=True)  # the same atlas, object for object
    assert (local / "zarr.json").is_file() and (local / "status" / "zarr.json").is_file()
    args = [*ARGS, "--scheduler", address]

    first = run_sweep("validate", url, *args)
    assert first.returncode == 0, first.stderr
    assert _units_line(first.stderr) == (0, 4)
    on_local = run_sweep("validate", str(local), *args)
    assert on_local.returncode == 0, on_local.stderr

    remote_group = st_store.open_validation(url)  # through the store's own reader (fsspec)
    local_group = xr.open_zarr(local, group="validation").load()
    assert (local_group.chain_verdict.values != 0).all()
    assert set(np.unique(remote_group.branch.values)) == {1, -1}
    _assert_same_group(remote_group, local_group)
    # bare xarray reads the S3 group too
    import s3fs

    bare = xr.open_zarr(s3fs.S3Map(prefix, s3=s3), group="validation").load()
    _assert_same_group(bare, local_group)
    assert first.stdout.splitlines()[1:] == on_local.stdout.splitlines()[1:]  # the same confusion matrix

    # a second run resumes: every unit is committed, nothing runs and no object of the group is rewritten
    objects = _group_objects(s3, prefix)
    markers = sorted(k for k in objects if k.startswith("chain_verdict/c/"))
    assert len(markers) == 4, markers
    again = run_sweep("validate", url, *args)
    assert again.returncode == 0, again.stderr
    assert _units_line(again.stderr) == (4, 0)
    assert _group_objects(s3, prefix) == objects
    assert again.stdout == first.stdout

    # two commit markers gone (a driver killed after those units' figures, before their commits): the next run
    # computes exactly those two units (their timings are new objects), keeps the others' objects as they are
    gone = markers[::3]
    for key in gone:
        s3.rm_file(f"{prefix}/validation/{key}")
    resumed = run_sweep("validate", url, *args)
    assert resumed.returncode == 0, resumed.stderr
    assert _units_line(resumed.stderr) == (2, 2)
    after = _group_objects(s3, prefix)
    assert set(after) == set(objects)
    redone = {k.split("/c/", 1)[1] for k in gone}
    changed = {k for k in objects if after[k] != objects[k]}
    assert all("/c/" in k for k in changed), changed  # no metadata rewritten: the template is kept
    assert {k.split("/c/", 1)[1] for k in changed} <= redone  # only chunks of the recomputed units
    assert {f"compute_seconds/c/{c}" for c in redone} <= changed  # and those were computed again
    _assert_same_group(st_store.open_validation(url), local_group)
