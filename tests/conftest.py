"""Shared fixtures: small campaign specs, subprocess helpers, real dask processes (ports: tests/ports.py)."""

from __future__ import annotations

import contextlib
import copy
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from sweep.runner import BLAS_ENV  # noqa: E402,F401  (one definition: the runner's)

SMALL_SPEC = {
    "lattice": {"cells": 12, "c2": 1.0, "boundary": "paper"},
    "grid": {"omega": {"start": -0.1, "stop": 0.6, "num": 8}, "c1": {"start": 0.15, "stop": 0.75, "num": 5},
             "h": [0.05], "gamma": [0.04], "branch": "both"},
    "solver": {"method": "phase-locked", "tol": 1e-10, "max_iter": 30},
    "run": {"store": "atlas.zarr", "c1_per_unit": 2},
}


def spec_dict(store: str | os.PathLike, **grid) -> dict:
    d = copy.deepcopy(SMALL_SPEC)
    d["run"]["store"] = os.fspath(store)
    d["grid"].update(grid)
    return d


@pytest.fixture
def small_spec(tmp_path) -> dict:
    """A small spec (2 x 1 x 1 x 5 x 8 points, 6 units) whose store is in tmp_path."""
    return spec_dict(tmp_path / "atlas.zarr")


def write_spec(path: Path, spec: dict) -> Path:
    path.write_text(json.dumps(spec))
    return path


def child_env(**extra) -> dict:
    env = dict(os.environ, **BLAS_ENV, **extra)
    env["PYTHONWARNINGS"] = "ignore"
    return env


def sweep_cmd(*args: str) -> list[str]:
    return [sys.executable, "-m", "sweep.cli", *args]


def run_sweep(*args: str, cwd=None, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run(sweep_cmd(*args), cwd=cwd, env=child_env(), capture_output=True, text=True,
                          timeout=timeout)


def reference_atlas(spec: dict) -> dict[str, np.ndarray]:
    """Every variable of a spec's atlas computed in this process, unit by unit, with no dask and no store.

    With one BLAS thread, as the workers run (``BLAS_ENV``): the comparison is bit for bit, and a threaded
    BLAS may sum in another order."""
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=1):
        return _reference_atlas(spec)


def _reference_atlas(spec: dict) -> dict[str, np.ndarray]:
    from sweep.plan import make_plan
    from sweep.spec import parse_spec
    from workers.states import VARIABLES
    from workers.unit import compute_unit

    s = parse_spec(spec)
    plan = make_plan(s)
    axes = s.axes
    out = {name: np.zeros(plan.shape, dtype=dtype) for name, dtype in VARIABLES.items()}
    for unit in plan.units():
        arrays = compute_unit(axes["omega"], axes["c1"][unit.c1_start:unit.c1_stop], unit.h, unit.gamma,
                              unit.branch, cells=s.lattice.cells, c2=s.lattice.c2, boundary=s.lattice.boundary,
                              method=s.solver.method, tol=s.solver.tol, max_iter=s.solver.max_iter,
                              spectrum=s.solver.spectrum, audit_fraction=s.solver.audit_fraction)
        for name in VARIABLES:
            out[name][unit.selection] = arrays[name][None, None, None]
    return out


VALIDATION_TIMINGS = ("compute_seconds", "cpu_seconds")  # a unit's wall and CPU time: never the same twice


def assert_validation_equal(ds, reference, *, rtol: float = 0.0, coords: bool = False) -> None:
    """Two ``validation`` groups equal in every variable but :data:`VALIDATION_TIMINGS` (and in every coordinate
    with ``coords``): floats to ``rtol`` relative with NaN equal to NaN (``rtol = 0``: exactly), others exactly."""
    assert set(ds.data_vars) == set(reference.data_vars)
    for name in list(reference.data_vars) + (list(reference.coords) if coords else []):
        if name in VALIDATION_TIMINGS:
            continue
        a, b = ds[name].values, reference[name].values
        if rtol and a.dtype.kind == "f":
            np.testing.assert_allclose(a, b, rtol=rtol, atol=0, equal_nan=True, err_msg=name)
        else:
            np.testing.assert_array_equal(a, b, err_msg=name)


def assert_atlas_equal(ds, reference: dict[str, np.ndarray]) -> None:
    """Value for value in every variable (NaN equal to NaN)."""
    for name, ref in reference.items():
        np.testing.assert_array_equal(ds[name].values, ref, err_msg=f"variable {name}")


def kill_tree(proc: subprocess.Popen) -> None:
    """SIGKILL a process we started and everything in its session (start_new_session=True)."""
    import psutil

    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(proc.pid, signal.SIGKILL)
    with contextlib.suppress(psutil.NoSuchProcess):
        for child in psutil.Process(proc.pid).children(recursive=True):
            with contextlib.suppress(psutil.NoSuchProcess):
                child.kill()
    with contextlib.suppress(subprocess.TimeoutExpired):
        proc.wait(timeout=10)


def wait_for(predicate, timeout: float, interval: float = 0.1, what: str = "condition"):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        value = predicate()
        if value:
            return value
        time.sleep(interval)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


def advance_until(proc: subprocess.Popen, predicate, what: str, timeout: float = 600) -> None:
    """Let ``proc``'s session (a driver and its cluster, started with start_new_session=True) run in short
    slices, frozen with SIGSTOP in between, until ``predicate()`` holds; return with the session frozen
    (SIGCONT it, or kill it). The gate is an event (files in a store), not a clock: while the predicate is
    checked nothing can progress, so a campaign cannot finish behind the test's back on a loaded machine."""
    t0 = time.monotonic()
    while True:
        os.killpg(proc.pid, signal.SIGSTOP)
        checked = time.monotonic()
        if predicate():
            return
        if proc.poll() is not None or checked - t0 > timeout:
            raise AssertionError(f"the process ended or timed out before {what}")
        cost = time.monotonic() - checked
        os.killpg(proc.pid, signal.SIGCONT)
        # run about as long as a check takes (at least half the time running, so that the cluster's own
        # start-up timeouts are not eaten by frozen time), in slices short against the whole campaign
        time.sleep(min(max(0.02, cost), 0.2))


@pytest.fixture
def dead_port() -> int:
    """A port of 127.0.0.1 where nothing answers, and that nothing else can bind, for the test's life (a
    scheduler address that is down: :func:`tests.ports.refused_port`)."""
    from tests.ports import refused_port

    with refused_port() as port:
        yield port


def importorskip_unless_ci(name: str):
    """``pytest.importorskip`` locally; under CI=true a missing extra is an error, never a silent skip."""
    import importlib

    if os.environ.get("CI", "").strip().lower() in ("1", "true", "yes"):
        try:
            return importlib.import_module(name)
        except ImportError as exc:
            pytest.fail(f"CI=true and the test extra {name!r} is missing: {exc}", pytrace=False)
    return pytest.importorskip(name)


def _scheduler_address(sched_file: Path) -> str | None:
    """The address in a scheduler file, None while it is not written (:func:`tests.ports.scheduler_file_address`)."""
    from tests.ports import scheduler_file_address

    return scheduler_file_address(sched_file)


@pytest.fixture
def dask_processes(tmp_path):
    """A real `dask scheduler` and `dask worker` (2 processes, 1 thread each) on 127.0.0.1; yields the address.

    The scheduler binds port 0 and reports the port it got in its scheduler file (no probe-then-bind race)."""
    dask = Path(sys.executable).parent / "dask"
    env = child_env()
    log = open(tmp_path / "dask.log", "w")
    sched_file = tmp_path / "scheduler.json"
    scheduler = subprocess.Popen([str(dask), "scheduler", "--host", "127.0.0.1", "--port", "0",
                                  "--scheduler-file", str(sched_file),
                                  "--dashboard-address", "127.0.0.1:0", "--no-show"],
                                 env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    worker = None
    try:
        address = wait_for(lambda: _scheduler_address(sched_file), timeout=120, what="the scheduler file")
        worker = subprocess.Popen([str(dask), "worker", address, "--nworkers", "2", "--nthreads", "1",
                                   "--host", "127.0.0.1", "--no-dashboard", "--memory-limit", "0"],
                                  env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True,
                                  cwd=tmp_path)
        from distributed import Client

        with Client(address, timeout=30) as client:
            client.wait_for_workers(2, timeout=60)
        yield address
    finally:
        procs = [p for p in (worker, scheduler) if p is not None]
        for proc in procs:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGTERM)
        for proc in procs:
            try:
                proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                kill_tree(proc)
        log.close()
