"""Boundary tracing on the campaign engine: a small real atlas, a real LocalCluster, the store's own groups.

Consistency both ways (every class change between grid neighbours is within one grid cell of a traced curve;
every curve passes between grid points of different class), the queries of `sweep boundaries --c1/--omega`
against the traced points, and a SIGKILL of the tracing process mid-way (the rerun gives the same curves).
"""

from __future__ import annotations

import json
import shutil
import subprocess

import numpy as np
import pytest
import xarray as xr

import sweep
from sweep import boundaries as bnd
from sweep import store as st_store
from sweep.runner import BLAS_ENV, run_boundaries, run_campaign
from tests.conftest import child_env, kill_tree, run_sweep, spec_dict, sweep_cmd, wait_for
from workers.boundaries import CLASS_STABLE, CLASS_UNSTABLE, FLAGS, KINDS

# a shared 2-core machine can stretch the module fixture (an atlas and its tracing) far beyond the default timeout
pytestmark = [pytest.mark.cluster, pytest.mark.slow, pytest.mark.timeout(1800)]

GRID = dict(omega={"start": -0.1, "stop": 0.6, "num": 29}, c1={"start": 0.1, "stop": 0.9, "num": 17},
            h=[0.05], gamma=[0.04], branch="both")


@pytest.fixture(scope="module")
def traced(tmp_path_factory):
    from distributed import Client, LocalCluster

    tmp = tmp_path_factory.mktemp("bnd")
    spec = spec_dict(tmp / "atlas.zarr", **GRID)
    spec["run"]["c1_per_unit"] = 6
    # 24 cells, not the suite's usual 12: on 12 cells the s = -1 boundary still moves with the lattice size, so the
    # verdict puts finite-size and unresolved points between the stable and the unstable ones (on 24 and more
    # cells the stable region meets the converged instability directly, the edges this test traces)
    spec["lattice"]["cells"] = 24
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0",
                      env=dict(BLAS_ENV)) as cluster, Client(cluster) as client:
        store = run_campaign(spec, client=client, progress=False, say=None).store
        shutil.copytree(store, tmp / "untraced.zarr")
        result = run_boundaries(store, client=client, say=None)
    assert result.panels_traced == 2 and result.panels_failed == 0
    return tmp, store


def _grid_points(ds, table, branch, gamma, h):
    sl = ds.sel(branch=branch, gamma=gamma, h=h).transpose("c1", "omega")
    cls = bnd.classes(sl)
    m = (table.branch.values == branch) & np.isclose(table.h.values, h) & (table.kind.values == KINDS["stability"])
    return sl, cls, np.flatnonzero(m)


def _dist_to_polyline(px, py, xs, ys) -> float:
    """Distance from a point to a polyline (grid units)."""
    best = np.hypot(xs - px, ys - py).min()
    for x0, y0, x1, y1 in zip(xs, ys, xs[1:], ys[1:]):
        d = np.array([x1 - x0, y1 - y0])
        t = np.clip(((px - x0) * d[0] + (py - y0) * d[1]) / max(d @ d, 1e-300), 0, 1)
        best = min(best, np.hypot(x0 + t * d[0] - px, y0 + t * d[1] - py))
    return float(best)


def test_the_atlas_has_boundaries_to_trace(traced):
    _, store = traced
    table = xr.open_zarr(store, group="boundaries")  # the layout users read
    assert set(bnd.POINT_VARIABLES) <= set(table.data_vars) and set(bnd.CURVE_VARIABLES) <= set(table.data_vars)
    assert int((table.curve_kind.values == KINDS["stability"]).sum()) >= 1  # s = -1
    assert np.all(np.abs(table.residual.values[table.kind.values == KINDS["stability"]]) < 1e-12)


def test_consistency_both_ways(traced):
    _, store = traced
    ds = sweep.open_atlas(store).load()
    table = st_store.open_boundaries(store)
    domega = float(ds.omega[1] - ds.omega[0])
    dc1 = float(ds.c1[1] - ds.c1[0])
    changes = 0
    for branch in (1, -1):
        for h in (0.05,):
            sl, cls, idx = _grid_points(ds, table, branch, 0.04, h)
            w, c = sl.omega.values, sl.c1.values
            curves = [idx[table.curve_index.values[idx] == k] for k in np.unique(table.curve_index.values[idx])]
            # (1) every class change between grid neighbours lies within one grid cell of a traced curve
            for i in range(c.size):
                for j in range(w.size):
                    for di, dj in ((0, 1), (1, 0)):
                        if i + di >= c.size or j + dj >= w.size:
                            continue
                        if {cls[i, j], cls[i + di, j + dj]} != {CLASS_STABLE, CLASS_UNSTABLE}:
                            continue
                        changes += 1
                        px, py = (w[j] + w[j + dj]) / 2 / domega, (c[i] + c[i + di]) / 2 / dc1
                        d = min(_dist_to_polyline(px, py, table.omega.values[k] / domega,
                                                  table.c1.values[k] / dc1) for k in curves)
                        assert d <= 1.0, (branch, h, i, j, di, dj, d)
            # (2) every curve passes between grid points of different class: each of its grid-edge points lies on
            # a grid edge whose two ends differ
            for k in curves:
                on_edges = k[table.flag.values[k] == FLAGS["grid_edge"]]
                assert on_edges.size >= 1
                for p in on_edges:
                    pw, pc = float(table.omega.values[p]), float(table.c1.values[p])
                    row = np.flatnonzero(np.isclose(c, pc, atol=1e-12))
                    col = np.flatnonzero(np.isclose(w, pw, atol=1e-12))
                    if row.size:  # on a row: between omega[j] and omega[j + 1]
                        j = int(np.searchsorted(w, pw)) - 1
                        ends = {cls[row[0], j], cls[row[0], j + 1]}
                    else:
                        assert col.size, (pw, pc)
                        i = int(np.searchsorted(c, pc)) - 1
                        ends = {cls[i, col[0]], cls[i + 1, col[0]]}
                    assert ends == {CLASS_STABLE, CLASS_UNSTABLE}, (branch, h, pw, pc, ends)
    assert changes >= 10


def test_queries_along_c1_and_omega_match_the_traced_points(traced):
    _, store = traced
    ds = sweep.open_atlas(store).load()
    table = st_store.open_boundaries(store)
    sl, cls, idx = _grid_points(ds, table, -1, 0.04, 0.05)
    grid_pts = idx[table.flag.values[idx] == FLAGS["grid_edge"]]
    c1 = float(sl.c1.values[10])
    on_row = sorted(float(table.omega.values[p]) for p in grid_pts if np.isclose(table.c1.values[p], c1))
    assert on_row
    r = run_sweep("boundaries", store, "--branch", "-1", "--gamma", "0.04", "--h", "0.05", "--c1", repr(c1),
                  "--json")
    assert r.returncode == 0, r.stderr
    got = json.loads(r.stdout)["crossings"]
    np.testing.assert_allclose([x["omega"] for x in got if x["kind"] == "stability"], on_row, atol=1e-10)
    assert all(x["type"] in ("oscillatory", "exponential") for x in got)
    omega = float(sl.omega.values[20])
    on_col = sorted(float(table.c1.values[p]) for p in grid_pts if np.isclose(table.omega.values[p], omega))
    assert on_col
    r = run_sweep("boundaries", store, "--branch", "-1", "--gamma", "0.04", "--h", "0.05", "--omega",
                  repr(omega), "--json")
    assert r.returncode == 0, r.stderr
    got = json.loads(r.stdout)["crossings"]
    np.testing.assert_allclose([x["c1"] for x in got if x["kind"] == "stability"], on_col, atol=1e-10)
    bad = run_sweep("boundaries", store, "--branch", "-1", "--gamma", "0.04", "--h", "0.05", "--c1", "3")
    assert bad.returncode == 2 and bad.stderr.count("\n") == 1 and "--c1" in bad.stderr


def test_sigkill_mid_tracing_then_rerun_gives_the_same_curves(traced):
    tmp, store = traced
    untraced = tmp / "untraced.zarr"
    ohash = bnd.options_hash(bnd.options_doc())
    proc = subprocess.Popen(sweep_cmd("boundaries", str(untraced), "--workers", "1"), env=child_env(),
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        wait_for(lambda: st_store.boundary_panels_done(untraced, ohash), timeout=600, what="a first traced panel")
    finally:
        kill_tree(proc)
    assert proc.returncode is not None and proc.returncode < 0  # it was killed, not finished
    assert st_store.open_boundaries(untraced) is None  # killed before the table was written
    r = run_sweep("boundaries", str(untraced), "--workers", "1")
    assert r.returncode == 0, r.stderr
    assert "stale lock" in r.stderr and "to trace" in r.stderr
    got, ref = st_store.open_boundaries(untraced), st_store.open_boundaries(store)
    assert set(got.data_vars) == set(ref.data_vars)
    for name in ref.data_vars:
        np.testing.assert_array_equal(got[name].values, ref[name].values, err_msg=name)


def test_heatmap_draws_the_traced_curves_instead_of_the_contour(traced):
    from sweep import plots

    _, store = traced
    ds = sweep.open_atlas(store).load()
    table = st_store.open_boundaries(store)
    d = plots.plot_heatmap(ds, branch=-1, gamma=0.04, h=0.05, boundaries=table)
    assert not any(getattr(c, "filled", True) is False for c in d.ax.collections)  # no (unfilled) grid contour
    lines = [ln for v in d.traced.values() for ln in v if ln.get_linestyle() != "None"]
    drawn = np.concatenate([np.column_stack(ln.get_data()) for ln in lines])
    m = (table.branch.values == -1) & np.isclose(table.h.values, 0.05)
    want = np.column_stack([table.omega.values[m], table.c1.values[m]])
    # every traced point of the panel is drawn, and nothing else (closed curves repeat their first point)
    assert {tuple(p) for p in np.round(want, 12)} == {tuple(p) for p in np.round(drawn, 12)}
    styles = {k[1] for k in d.traced if k[0] == "stability"}
    assert styles and styles <= {"exponential", "oscillatory"}
