"""A SIGKILL of ``sweep validate`` (driver and cluster) mid-run: the rerun finishes, and its table equals an
uninterrupted validation of the same atlas, value for value (the timings aside)."""

from __future__ import annotations

import json
import re
import shutil
import signal
import subprocess

import pytest
import xarray as xr

from tests.conftest import (
    advance_until,
    assert_validation_equal,
    child_env,
    kill_tree,
    run_sweep,
    sweep_cmd,
    write_spec,
)

pytestmark = [pytest.mark.cluster, pytest.mark.slow]

SPEC = {"lattice": {"cells": 10}, "grid": {"omega": [0.25, 0.3, 0.37], "c1": [0.5, 0.6], "h": [0.05],
                                           "gamma": [0.04], "branch": [1, -1]}}
ARGS = ["--size", "8", "--seed", "1", "--T", "30", "--eps", "0.02", "--eps", "0.05", "--workers", "2"]


def committed(store) -> int:
    """Units committed: chunk files of the commit marker ``chain_verdict``."""
    d = store / "validation" / "chain_verdict" / "c"
    return sum(1 for p in d.rglob("*") if p.is_file() and not p.name.endswith(".partial")) if d.exists() else 0


def test_sigkill_during_validation_resumes_to_the_same_table(tmp_path):
    spec = json.loads(json.dumps(SPEC))
    spec["run"] = {"store": str(tmp_path / "a.zarr")}
    r = run_sweep("run", str(write_spec(tmp_path / "spec.json", spec)), "--workers", "2", "--no-progress")
    assert r.returncode == 0, r.stderr
    a, b = tmp_path / "a.zarr", tmp_path / "b.zarr"
    shutil.copytree(a, b)

    driver = subprocess.Popen(sweep_cmd("validate", str(a), *ARGS), env=child_env(), stdout=subprocess.DEVNULL,
                              stderr=subprocess.PIPE, start_new_session=True,
                              preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        advance_until(driver, lambda: committed(a) >= 2, "two validation units committed")
    finally:
        kill_tree(driver)
    n_units = 8 * 2
    assert 2 <= committed(a) < n_units  # killed mid-way

    again = run_sweep("validate", str(a), *ARGS)
    assert again.returncode == 0, again.stderr
    done_before = int(re.search(r"units; (\d+) done", again.stderr).group(1))
    assert 2 <= done_before < n_units  # the rerun kept the committed units and ran the rest
    fresh = run_sweep("validate", str(b), *ARGS)
    assert fresh.returncode == 0, fresh.stderr

    va = xr.open_zarr(a, group="validation").load()
    vb = xr.open_zarr(b, group="validation").load()
    assert (va.chain_verdict.values != 0).all()
    assert_validation_equal(va, vb)
    assert va.attrs == vb.attrs
    assert again.stdout.splitlines()[1:] == fresh.stdout.splitlines()[1:]  # the same confusion matrix
