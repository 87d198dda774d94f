"""Real SIGKILLs mid-campaign: of a worker process (the campaign goes on) and of the driver (resume finishes)."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import threading
from pathlib import Path

import numpy as np
import psutil
import pytest

import sweep
from sweep import store as st_store
from sweep.plan import DONE, PENDING, make_plan
from sweep.runner import BLAS_ENV, run_campaign
from sweep.spec import parse_spec
from tests.conftest import (
    advance_until,
    assert_atlas_equal,
    child_env,
    kill_tree,
    reference_atlas,
    run_sweep,
    spec_dict,
    sweep_cmd,
    wait_for,
    write_spec,
)
from workers import status as st

pytestmark = [pytest.mark.cluster, pytest.mark.slow]


def long_spec(store, n_omega: int = 120) -> dict:
    """32 units of about 0.1 s each: a few seconds on 2 workers, long enough to kill something mid-way."""
    return spec_dict(store, omega={"start": -0.1, "stop": 0.6, "num": n_omega},
                     c1={"start": 0.1, "stop": 0.85, "num": 16}, h=[0.05, 0.07])


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    return reference_atlas(long_spec(tmp_path_factory.mktemp("ref") / "unused.zarr"))


def _done(plan, path: Path) -> int:
    try:
        return st_store.scan(plan, path).count(DONE)
    except Exception:  # the template is not there yet
        return 0


def test_sigkill_of_a_worker_mid_campaign(tmp_path, reference):
    from distributed import Client, LocalCluster

    spec = long_spec(tmp_path / "atlas.zarr")
    killed = threading.Event()
    pids = {}

    def on_unit(result):
        if not killed.is_set() and len(pids) and result.unit.index[3] >= 1:
            os.kill(pids["victim"], signal.SIGKILL)
            killed.set()

    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0",
                      env=dict(BLAS_ENV)) as cluster, \
            Client(cluster) as client:
        worker_pids = client.run(os.getpid)
        pids["victim"] = sorted(worker_pids.values())[0]
        result = run_campaign(spec, client=client, on_unit=on_unit, progress=False)
        assert killed.is_set()
        assert not psutil.pid_exists(pids["victim"]) or psutil.Process(pids["victim"]).status() == "zombie"
    assert result.units_failed == 0 and result.units_computed == make_plan(parse_spec(spec)).n_units
    ds = sweep.open_atlas(result.store).load()
    assert (ds.status.values != st.NOT_COMPUTED).all() and (ds.status.values != st.FAILED).all()
    assert_atlas_equal(ds, reference)


def _start_driver(tmp_path):
    """`sweep run` of the long spec in its own session (2 embedded workers): (spec, store path, plan, process)."""
    spec = long_spec(tmp_path / "atlas.zarr")
    path = Path(spec["run"]["store"])
    plan = make_plan(parse_spec(spec))
    spec_file = write_spec(tmp_path / "spec.json", spec)
    cmd = sweep_cmd("run", str(spec_file), "--workers", "2", "--dashboard", "none", "--no-progress")
    # SIGINT back to its default in the driver, as for a terminal's foreground job: a test run started in the
    # background of a non-interactive shell inherits SIGINT ignored, and Python keeps an ignored SIGINT ignored
    driver = subprocess.Popen(cmd, env=child_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                              start_new_session=True, preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    return spec, path, plan, driver


def test_sigkill_of_the_driver_then_resume_computes_only_the_missing_units(tmp_path, reference):
    spec, path, plan, driver = _start_driver(tmp_path)
    try:
        advance_until(driver, lambda: _done(plan, path) >= 3, "3 committed units")
        children = psutil.Process(driver.pid).children(recursive=True)
        assert _done(plan, path) < plan.n_units  # frozen mid-campaign
        os.kill(driver.pid, signal.SIGKILL)
        with contextlib.suppress(ProcessLookupError):
            os.killpg(driver.pid, signal.SIGCONT)  # its (stopped) workers must notice the death and exit
        driver.wait(timeout=10)
        # the embedded cluster's processes go down with the driver
        wait_for(lambda: not [c for c in children if c.is_running() and c.status() != psutil.STATUS_ZOMBIE],
                 timeout=30, what="the killed driver's workers to exit")
    finally:
        kill_tree(driver)
    scan = st_store.scan(plan, path)
    done_before = [plan.unit(i) for i in zip(*np.nonzero(scan.states == DONE))]
    pending_before = int((scan.states == PENDING).sum())
    assert done_before and pending_before, "the kill came too late or too early to test a resume"
    stamps = {u.name: st_store.chunk_file(path, "status", u).stat().st_mtime_ns for u in done_before}
    assert (path / st_store.LOCK_NAME).exists()  # the dead driver's lock is still there

    proc = run_sweep("resume", str(path), "--workers", "2", "--dashboard", "none", "--no-progress")
    assert proc.returncode == 0, proc.stderr
    assert "stale lock" in proc.stderr and "no longer exists" in proc.stderr
    assert f"{len(done_before)} of {plan.n_units} units done, {pending_before} to compute" in proc.stderr
    assert f"done: {pending_before} units computed" in proc.stderr
    for u in done_before:  # committed units were not recomputed
        assert st_store.chunk_file(path, "status", u).stat().st_mtime_ns == stamps[u.name], u.name
    assert not list(path.rglob("*.partial"))
    assert_atlas_equal(sweep.open_atlas(path).load(), reference)


def test_a_second_concurrent_run_is_refused(tmp_path):
    spec = long_spec(tmp_path / "atlas.zarr", n_omega=400)  # about 10 s on one worker: time for two refusals
    path = Path(spec["run"]["store"])
    spec_file = write_spec(tmp_path / "spec.json", spec)
    first = subprocess.Popen(sweep_cmd("run", str(spec_file), "--workers", "1", "--dashboard", "none", "--no-progress"),
                             env=child_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                             start_new_session=True)
    try:
        wait_for(lambda: (path / "zarr.json").exists() and (path / st_store.LOCK_NAME).exists(), timeout=60,
                 what="the first run to lock the store")
        os.killpg(first.pid, signal.SIGSTOP)  # alive, holding the lock, and it cannot finish meanwhile
        snapshot = (path / st_store.LOCK_NAME).read_text()
        second = run_sweep("run", str(spec_file), "--workers", "1", "--no-progress")
        assert first.poll() is None
        assert second.returncode == 1
        errors = [line for line in second.stderr.strip().splitlines() if line.startswith("error:")]
        assert len(errors) == 1 and "being written by another run" in errors[0] and str(first.pid) in errors[0]
        assert (path / st_store.LOCK_NAME).read_text() == snapshot
        resumed = run_sweep("resume", str(path), "--workers", "1", "--no-progress")
        assert resumed.returncode == 1 and "being written by another run" in resumed.stderr
        os.killpg(first.pid, signal.SIGCONT)
        first.wait(timeout=600)
        assert first.returncode == 0, first.stderr.read()
    finally:
        kill_tree(first)
    assert not (path / st_store.LOCK_NAME).exists()


def test_ctrl_c_stops_cleanly_and_resume_continues(tmp_path, reference):
    spec, path, plan, driver = _start_driver(tmp_path)
    try:
        advance_until(driver, lambda: _done(plan, path) >= 2, "2 committed units")
        assert _done(plan, path) < plan.n_units  # frozen mid-campaign
        # wake the session, then what a terminal does on Ctrl-C: SIGINT to the whole process group (a SIGINT
        # queued while the session was stopped was seen lost once; the units left cannot finish in between)
        os.killpg(driver.pid, signal.SIGCONT)
        os.killpg(driver.pid, signal.SIGINT)
        _, err = driver.communicate(timeout=300)
    finally:
        kill_tree(driver)
    assert driver.returncode == 130, err
    assert "continue with `sweep resume" in err
    assert not (path / st_store.LOCK_NAME).exists()  # released
    scan = st_store.scan(plan, path)
    assert (scan.states == PENDING).any(), "the campaign finished before the interrupt"
    proc = run_sweep("resume", str(path), "--workers", "2", "--dashboard", "none", "--no-progress")
    assert proc.returncode == 0, proc.stderr
    assert "stale lock" not in proc.stderr
    assert_atlas_equal(sweep.open_atlas(path).load(), reference)
