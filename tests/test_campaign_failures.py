"""A unit that raises and a unit that keeps killing its workers end as status "failed"; the campaign goes on."""

from __future__ import annotations

import json

import dask
import numpy as np
import pytest

import sweep
from sweep.plan import FAILED as UNIT_FAILED
from sweep.plan import make_plan
from sweep.runner import run_campaign
from sweep.spec import parse_spec
from sweep.store import scan, store_path
from tests.conftest import BLAS_ENV, reference_atlas, run_sweep
from workers import status as st

pytestmark = [pytest.mark.cluster, pytest.mark.slow]


def _saboteur(raise_c1: float, kill_c1: float):
    """A worker plugin that breaks ``compute_unit`` on every worker, also on the ones started later."""
    from distributed import WorkerPlugin

    class Saboteur(WorkerPlugin):
        name = "saboteur"

        def setup(self, worker):
            import os

            import workers.unit as wu

            real = wu.compute_unit

            def broken(omega, c1_values, h, gamma, branch, **kw):
                first = float(np.atleast_1d(c1_values)[0])
                if branch == 1 and abs(first - raise_c1) < 1e-12:
                    raise RuntimeError("injected failure")
                if branch == -1 and abs(first - kill_c1) < 1e-12:
                    os._exit(13)  # the worker process dies
                return real(omega, c1_values, h, gamma, branch, **kw)

            wu.compute_unit = broken

    return Saboteur()


def test_raising_and_worker_killing_units_end_failed_and_the_campaign_goes_on(small_spec):
    from distributed import Client, LocalCluster

    small_spec["run"]["retries"] = 1
    small_spec["run"]["window"] = 1  # one unit in flight: a dying worker takes no other unit with it
    spec = parse_spec(small_spec)
    plan = make_plan(spec)
    c1 = spec.axes["c1"]
    messages = []
    with dask.config.set({"distributed.scheduler.allowed-failures": 1}), \
            LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0",
                         env=dict(BLAS_ENV)) as cluster, Client(cluster) as client:
        client.register_plugin(_saboteur(raise_c1=float(c1[2]), kill_c1=float(c1[4])))
        result = run_campaign(spec, client=client, progress=False, say=messages.append)
    raised, killer = plan.unit((0, 0, 0, 1)), plan.unit((1, 0, 0, 2))
    assert result.units_failed == 2 and result.units_computed == plan.n_units - 2
    text = "\n".join(messages)
    assert f"unit {raised.name}" in text and "injected failure" in text
    assert f"unit {killer.name}" in text and "KilledWorker" in text
    ds = sweep.open_atlas(spec.run.store).load()
    ref = reference_atlas(small_spec)
    bad = np.zeros(plan.shape, dtype=bool)
    bad[raised.selection] = bad[killer.selection] = True
    assert (ds.status.values[bad] == st.FAILED).all()
    assert np.isnan(ds.power.values[bad]).all()
    for name in ref:  # every other unit is as in a clean run
        np.testing.assert_array_equal(ds[name].values[~bad], ref[name][~bad], err_msg=name)
    states = scan(plan, store_path(spec.run.store)).states
    assert (states == UNIT_FAILED).sum() == 2

    rep = json.loads(run_sweep("status", spec.run.store, "--json").stdout)
    assert rep["units"]["failed"] == 2 and rep["points"]["failed"] == (2 + 1) * 8
    plain = run_sweep("resume", spec.run.store, "--workers", "1", "--dashboard", "none", "--no-progress")
    assert plain.returncode == 0 and "nothing to compute" in plain.stderr and "--retry-failed" in plain.stderr
    again = run_sweep("resume", spec.run.store, "--retry-failed", "--workers", "2", "--dashboard", "none",
                      "--no-progress")
    assert again.returncode == 0, again.stderr
    assert "done: 2 units computed, 0 failed" in again.stderr
    ds = sweep.open_atlas(spec.run.store).load()
    for name in ref:
        np.testing.assert_array_equal(ds[name].values, ref[name], err_msg=name)
