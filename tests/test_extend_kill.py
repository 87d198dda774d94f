"""Real SIGKILLs of `sweep extend`: while staging, at the switch, in the re-layout of the existing data, and while
the new units compute; the same command (or `sweep extend STORE` alone) run again gives the atlas computed from
scratch on the grown grid, value for value and marker for marker.

The kill points of the re-layout are events, not times: with ``SWEEP_EXTEND_STOP_AT=PHASE:N`` the driver stops
itself (SIGSTOP) at its N-th step of that phase, the test sees it stopped and SIGKILLs its session.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import subprocess
from pathlib import Path

import psutil
import pytest

from sweep import extend
from sweep import store as st_store
from sweep.plan import DONE, PENDING, make_plan
from sweep.runner import BLAS_ENV, run_campaign
from tests.conftest import advance_until, child_env, kill_tree, run_sweep, sweep_cmd, wait_for
from tests.extend_support import assert_same_atlas, base_spec, grown_dict

pytestmark = [pytest.mark.cluster, pytest.mark.slow]

# the old panel keeps its first block in place, moves its last one, gets a new block; three new panels
ADD = {"branch": [-1], "gamma": [0.06], "c1": [0.5]}
ARGS = ("--branch", "-1", "--gamma", "0.06", "--c1", "0.5")


@pytest.fixture(scope="module")
def atlases(tmp_path_factory):
    """The base atlas and the grown grid's atlas computed from scratch."""
    from distributed import Client, LocalCluster

    tmp = tmp_path_factory.mktemp("kill")
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0",
                      env=dict(BLAS_ENV)) as cluster, Client(cluster) as client:
        run_campaign(base_spec(tmp / "base.zarr"), client=client, progress=False, say=None)
        run_campaign(grown_dict(tmp / "scratch.zarr", ADD), client=client, progress=False, say=None)
    return tmp / "base.zarr", tmp / "scratch.zarr"


def _start(path: Path, *args: str, stop_at: str | None = None) -> subprocess.Popen:
    env = child_env(**({"SWEEP_EXTEND_STOP_AT": stop_at} if stop_at else {}))
    return subprocess.Popen(sweep_cmd("extend", str(path), *args, "--workers", "2", "--dashboard", "none",
                                      "--no-progress"), env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, start_new_session=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))


def _stopped(proc: subprocess.Popen) -> bool:
    if proc.poll() is not None:
        raise AssertionError(f"`sweep extend` ended ({proc.returncode}) before its stop point: "
                             f"{proc.stderr.read()[-2000:]}")
    return psutil.Process(proc.pid).status() == psutil.STATUS_STOPPED


def _kill(proc: subprocess.Popen) -> None:
    children = psutil.Process(proc.pid).children(recursive=True)
    os.killpg(proc.pid, signal.SIGKILL)
    with contextlib.suppress(ProcessLookupError):
        os.killpg(proc.pid, signal.SIGCONT)
    proc.wait(timeout=30)
    wait_for(lambda: not [c for c in children if c.is_running() and c.status() != psutil.STATUS_ZOMBIE],
             timeout=60, what="the killed driver's processes to exit")


# apply steps: 1-2 obsolete chunks deleted, 3-5 staged chunks copied (status last), 6 root metadata, 7 consolidated,
# 8 journal "applied", 9 stage removed
@pytest.mark.parametrize("stop_at, phase", [("stage:1", "staging"), ("switch:1", "switched"),
                                            ("apply:4", "switched"), ("apply:8", "applied")])
def test_sigkill_during_the_relayout_then_rerun_equals_scratch(atlases, tmp_path, stop_at, phase):
    base, scratch = atlases
    path = tmp_path / "atlas.zarr"
    shutil.copytree(base, path)
    proc = _start(path, *ARGS, stop_at=stop_at)
    try:
        wait_for(lambda: _stopped(proc), timeout=300, what=f"`sweep extend` to reach {stop_at}")
        _kill(proc)
    finally:
        kill_tree(proc)
    journal = extend.read_journal(path)
    assert journal is not None and journal["phase"] == phase, journal
    again = run_sweep("extend", str(path), "--workers", "2", "--dashboard", "none", "--no-progress")
    assert again.returncode == 0, again.stderr
    assert "stale lock" in again.stderr
    assert extend.read_journal(path) is None
    assert not list(path.rglob("*.partial"))
    assert_same_atlas(path, scratch)


def test_sigkill_while_the_new_units_compute_then_the_same_command_equals_scratch(atlases, tmp_path):
    base, scratch = atlases
    path = tmp_path / "atlas.zarr"
    shutil.copytree(base, path)
    plan = make_plan(st_store.read_spec(scratch).with_store(os.fspath(path)))

    def done() -> int:
        try:
            if extend.read_journal(path) is not None or st_store.read_attrs(path)["sweep_spec_hash"] != plan.hash:
                return 0
            return st_store.scan(plan, path).count(DONE)
        except Exception:
            return 0

    proc = _start(path, *ARGS)
    try:
        advance_until(proc, lambda: done() >= 4, "2 new units committed after the 2 kept and moved")
        _kill(proc)
    finally:
        kill_tree(proc)
    assert (st_store.scan(plan, path).states == PENDING).any(), "the kill came too late"
    again = run_sweep("extend", str(path), *ARGS, "--workers", "2", "--dashboard", "none", "--no-progress")
    assert again.returncode == 0, again.stderr
    assert "nothing to add" in again.stderr
    assert_same_atlas(path, scratch)
