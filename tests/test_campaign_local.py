"""End to end on an embedded LocalCluster (real worker processes): schema, values, API, stop and resume."""

from __future__ import annotations

import json
import os
import subprocess
import threading

import numpy as np
import pytest
import xarray as xr

import sweep
from sweep import queries
from sweep.runner import run_campaign
from sweep.spec import parse_spec, spec_hash
from tests.conftest import assert_atlas_equal, child_env, reference_atlas, run_sweep, spec_dict, sweep_cmd, write_spec
from workers import status as st
from workers import verdict as vd
from workers.states import VARIABLES, solve_point

pytestmark = pytest.mark.cluster


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    """One campaign of the small spec through the CLI on a 2-worker LocalCluster."""
    from tests.conftest import spec_dict

    tmp = tmp_path_factory.mktemp("local")
    spec = spec_dict(tmp / "atlas.zarr")
    path = write_spec(tmp / "spec.json", spec)
    proc = run_sweep("run", str(path), "--workers", "2", "--dashboard", ":0")
    assert proc.returncode == 0, proc.stderr
    return spec, tmp / "atlas.zarr", proc


def test_cli_run_prints_estimate_dashboard_and_summary(finished):
    spec, store, proc = finished
    err = proc.stderr
    assert "plan: 80 points in 6 units" in err
    assert "dashboard: http://" in err
    assert "done: 6 units computed, 0 failed, 80 points" in err


def test_atlas_dims_variables_attributes_and_flags(finished):
    spec, store, _ = finished
    ds = xr.open_zarr(store)
    assert tuple(ds["power"].dims) == ("branch", "gamma", "h", "c1", "omega")
    assert dict(ds.sizes) == {"branch": 2, "gamma": 1, "h": 1, "c1": 5, "omega": 8}
    assert list(ds["branch"].values) == [1, -1]
    assert set(ds.data_vars) == set(VARIABLES)
    assert ds["status"].attrs["flag_meanings"] == st.FLAG_MEANINGS
    assert ds["status"].attrs["flag_values"] == st.FLAG_VALUES
    assert ds.attrs["sweep_spec_hash"] == spec_hash(parse_spec(spec))
    status = ds["status"].values
    assert (status != st.NOT_COMPUTED).all() and (status != st.FAILED).all()
    assert (status == st.OK).sum() > 40 and (status == st.BELOW_ONSET).sum() > 0
    for name, dtype in VARIABLES.items():
        if np.dtype(dtype).kind == "f":
            assert np.isnan(ds[name].values[status != st.OK]).all(), name
            # NaN outside its validity / where not audited / where no larger lattice was needed
            if name not in ("power_paper", "spectrum_audit", "max_re_lambda_large"):
                assert np.isfinite(ds[name].values[status == st.OK]).all(), name


def test_atlas_equals_the_units_computed_directly(finished):
    spec, store, _ = finished
    assert_atlas_equal(sweep.open_atlas(store).load(), reference_atlas(spec))


@pytest.mark.parametrize("where", [(0, 1, 4), (1, 0, 6), (1, 3, 7), (0, 4, 2)])
def test_values_equal_sweep_point(finished, where):
    spec, store, _ = finished
    ib, ic, io = where
    ds = sweep.open_atlas(store).isel(branch=ib, gamma=0, h=0, c1=ic, omega=io).load()
    args = {"omega": float(ds.omega), "c1": float(ds.c1), "h": float(ds.h), "gamma": float(ds.gamma),
            "branch": int(ds.branch)}
    proc = run_sweep("point", *[f"--{k}={v!r}" for k, v in args.items()], "--cells", "12", "--json")
    assert proc.returncode == 0, proc.stderr
    point = json.loads(proc.stdout)
    assert point["status_code"] == int(ds.status)
    if int(ds.status) != st.OK:
        assert np.isnan(float(ds.power))
        return
    for name in ("power", "edge_amplitude", "localization", "power_paper"):
        if point[name] is None:  # JSON null for NaN (power_paper outside its validity)
            assert np.isnan(float(ds[name])), name
            continue
        np.testing.assert_allclose(float(ds[name]), point[name], rtol=1e-7, atol=1e-10, err_msg=name)
    np.testing.assert_allclose(float(ds.max_re_lambda), point["max_re_lambda"], rtol=0, atol=1e-8)
    np.testing.assert_allclose(float(ds.leading_imag), abs(point["leading_eigenvalue"][1]), rtol=0, atol=1e-8)
    np.testing.assert_allclose(float(ds.mode_localization), point["mode_localization"], rtol=1e-5, atol=1e-6)
    state = solve_point(args["omega"], args["c1"], args["h"], args["gamma"], args["branch"], cells=12)
    np.testing.assert_allclose(float(ds.power), state.power, rtol=1e-7)


def test_status_and_show(finished):
    spec, store, _ = finished
    proc = run_sweep("status", str(store), "--json")
    assert proc.returncode == 0, proc.stderr
    rep = json.loads(proc.stdout)
    assert rep["units"] == {"total": 6, "done": 6, "failed": 0, "pending": 0, "torn": 0}
    assert rep["points"]["done"] == 80 and rep["last_run"]["points"] == 80
    proc = run_sweep("show", str(store))
    assert proc.returncode == 0, proc.stderr
    assert "max Re lambda <= 1e-06" in proc.stdout and len(proc.stdout.strip().splitlines()) == 4
    assert "finite-size" in proc.stdout.splitlines()[1]


def test_queries_on_the_atlas(finished):
    spec, store, _ = finished
    ds = sweep.open_atlas(store)
    mask = queries.stable_mask(ds).load()
    assert mask.attrs["tol"] == queries.STABILITY_TOL
    ok = ds.status.values == st.OK
    np.testing.assert_array_equal(mask.values, ok & (ds.max_re_lambda.values <= 1e-6))
    # the verdict: no_state where there is no state; stable exactly where the reference lattice is; and an
    # instability's rate on the largest lattice used is stored next to it
    v = ds.verdict.values
    np.testing.assert_array_equal(v == vd.NO_STATE, ~ok)
    np.testing.assert_array_equal(v == vd.STABLE, mask.values)
    judged = ok & ~mask.values
    assert np.isin(v[judged], [vd.UNSTABLE, vd.FINITE_SIZE, vd.UNRESOLVED]).all()
    large = ds.max_re_lambda_large.values
    assert np.isfinite(large[np.isin(v, [vd.UNSTABLE, vd.FINITE_SIZE])]).all() and np.isnan(large[~judged]).all()
    rows = queries.summary_rows(ds)
    assert sum(r["finite_size"] + r["unstable"] + r["unresolved"] for r in rows) == int(judged.sum())
    frac = queries.stable_fraction(ds).load()
    for ib in range(2):
        sel = ok[ib, 0, 0]
        expect = mask.values[ib, 0, 0][sel].sum() / sel.sum()
        np.testing.assert_allclose(float(frac.isel(branch=ib, gamma=0, h=0)), expect)
    growth = queries.largest_growth(ds)
    lam = np.where(ok, ds.max_re_lambda.values, -np.inf)
    for ib in range(2):
        g = growth.isel(branch=ib, gamma=0, h=0)
        k = np.unravel_index(np.argmax(lam[ib, 0, 0]), lam[ib, 0, 0].shape)
        assert float(g.max_re_lambda) == lam[ib, 0, 0][k]
        assert float(g.c1_at) == ds.c1.values[k[0]] and float(g.omega_at) == ds.omega.values[k[1]]


def test_python_api_stop_event_callback_and_resume(small_spec, tmp_path):
    """sweep.run-like engine with a stop event after the first unit, then sweep.resume finishes it."""
    from distributed import Client, LocalCluster

    seen = []
    stop = threading.Event()

    def on_unit(result):
        seen.append(result.unit.name)
        stop.set()  # stop submitting after the first completion; units in flight finish

    small_spec["run"]["window"] = 2
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0") as cluster, \
            Client(cluster) as client:
        result = run_campaign(small_spec, client=client, stop=stop, on_unit=on_unit, progress=False)
        assert result.stopped and 1 <= result.units_computed <= 2 and len(seen) == result.units_computed
        store = sweep.resume(result.store, client=client, progress=False)
    ds = sweep.open_atlas(store)
    assert isinstance(ds, xr.Dataset)
    assert_atlas_equal(ds.load(), reference_atlas(small_spec))
    assert sweep.run(small_spec, client=None, workers=1, progress=False) == result.store  # complete: no cluster


def test_asynchronous_driver_on_an_event_loop(small_spec):
    """Campaign.arun with an asynchronous Client on the caller's loop (what a service does)."""
    import asyncio

    from distributed import Client, LocalCluster

    from sweep.runner import Campaign

    seen = []

    async def main():
        async with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0",
                                asynchronous=True) as cluster, Client(cluster, asynchronous=True) as client:
            campaign = await asyncio.to_thread(Campaign(parse_spec(small_spec), progress=False, say=None).prepare)
            try:
                return await campaign.arun(client, on_unit=lambda r: seen.append(r.unit.name))
            finally:
                await asyncio.to_thread(campaign.close)

    result = asyncio.run(main())
    assert result.units_computed == 6 and len(seen) == 6 and not result.stopped
    assert_atlas_equal(sweep.open_atlas(small_spec["run"]["store"]).load(), reference_atlas(small_spec))


@pytest.mark.parametrize("command", ["resume", "status", "show", "verify"])
def test_store_commands_refuse_a_path_that_is_not_an_atlas(tmp_path, command):
    """A missing path, a directory of other files and a zarr group of another program: one line naming
    `STORE`, exit code 2, nothing written."""
    import zarr

    (tmp_path / "notes").mkdir()
    (tmp_path / "notes" / "thesis.tex").write_text("keep me")
    zarr.open_group(os.fspath(tmp_path / "plain.zarr"), mode="w").create_array("x", shape=(3,), dtype="f8")
    before = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*"))
    for target in ("missing.zarr", "notes", "plain.zarr"):
        r = run_sweep(command, target, cwd=tmp_path)
        assert r.returncode == 2, (target, r.stderr)
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("error: `STORE`"), (target, r.stderr)
        assert "Traceback" not in r.stderr
    assert sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*")) == before


@pytest.mark.parametrize("args", [["submit", "spec.json"], ["watch", "c0ffee"], ["cancel", "c0ffee"]])
def test_service_commands_without_a_server_or_a_token_say_so_in_one_line(tmp_path, args):
    """No service listening and no token anywhere: one line naming the server, no traceback."""
    import socket

    write_spec(tmp_path / "spec.json", spec_dict(tmp_path / "atlas.zarr"))
    with socket.socket() as s:  # a port that is bound and not listening: connections are refused
        s.bind(("127.0.0.1", 0))
        url = f"http://127.0.0.1:{s.getsockname()[1]}"
        env = {k: v for k, v in child_env().items() if not k.startswith("SWEEP_")}
        r = subprocess.run(sweep_cmd(*args, "--server", url), cwd=tmp_path, env=env, capture_output=True, text=True,
                           timeout=120)
    lines = r.stderr.strip().splitlines()
    assert r.returncode != 0 and len(lines) == 1 and url in lines[0], r.stderr
    assert "Traceback" not in r.stderr
    # a token file that does not exist is bad input: exit code 2, naming the flag
    r = subprocess.run(sweep_cmd(*args, "--server", url, "--token-file", "nope"), cwd=tmp_path, env=env,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and r.stderr.strip().count("\n") == 0 and "`--token-file`" in r.stderr, r.stderr
