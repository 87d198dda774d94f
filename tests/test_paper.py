"""``sweep paper --quick``: every figure is made, from the atlases and simulations it claims.

One quick run (about a minute on 2 cores) into a temporary OUTDIR is shared by the tests; a second
run of the command itself (``python -m sweep.cli paper OUTDIR --quick``) then reuses the complete
stores and redraws everything.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
import tomllib

import numpy as np
import pytest
from numpy.testing import assert_allclose, assert_array_equal

import sweep
from sweep import paper as pp
from sweep import plots
from sweep.cli import main
from workers import status as st

pytestmark = pytest.mark.slow

FIGURES = ("fig2_zero_spectrum", "fig3_power", "fig4_states", "fig5_heatmaps", "fig6_dynamics", "extra_branches",
           "extra_chart")


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    outdir = tmp_path_factory.mktemp("paper")
    records = pp.paper(outdir, quick=True, workers=2, progress=False)
    return outdir, {r.key: r for r in records}


def test_builtin_specs_are_package_data_and_valid():
    from sweep.spec import parse_spec

    for name in pp.SPEC_NAMES:
        spec = pp.builtin_spec(name)
        parse_spec(spec)
        q = pp.quick_variant(spec)
        parse_spec(q)
        assert q["lattice"]["cells"] == pp.QUICK["cells"]
        assert tomllib.loads(pp.to_toml(spec)) == spec
    fig5 = pp.builtin_spec("paper_fig5_driven")
    assert fig5["grid"]["omega"] == {"start": -0.1, "stop": 0.6, "num": 141}
    assert fig5["grid"]["c1"] == {"start": 0.05, "stop": 0.95, "num": 91}
    assert fig5["lattice"]["cells"] == 50
    # the quick grid keeps every stride-th point of the full one
    for name in pp.SPEC_NAMES:
        spec = pp.builtin_spec(name)
        for axis, full in spec["grid"].items():
            if isinstance(full, dict):
                q = pp.quick_variant(spec)["grid"][axis]
                assert_allclose(np.linspace(q["start"], q["stop"], q["num"]),
                                np.linspace(full["start"], full["stop"], full["num"])[:: pp.QUICK["stride"]],
                                rtol=0, atol=1e-15)


def test_every_figure_is_written_and_indexed(quick):
    outdir, records = quick
    assert set(records) == {"fig2", "fig3", "fig4", "fig5", "fig6", "extra_branches", "extra_chart"}
    index = (outdir / "index.md").read_text()
    html = (outdir / "index.html").read_text()
    for stem in FIGURES:
        png, pdf = outdir / f"{stem}.png", outdir / f"{stem}.pdf"
        assert png.stat().st_size > 20_000, stem
        assert pdf.read_bytes().startswith(b"%PDF") and pdf.stat().st_size > 10_000, stem
        assert f"({stem}.png)" in index and f"src='{stem}.png'" in html
    assert "sign of h is not physics" in index
    # the specs as run, re-runnable with `sweep run`
    for name in pp.SPEC_NAMES:
        spec = tomllib.loads((outdir / "specs" / f"{name}-quick.toml").read_text())
        assert spec["grid"] == pp.quick_variant(pp.builtin_spec(name))["grid"]
    assert not re.search(r"/(home|root|Users|work)/", index)


def test_atlases_are_complete_campaign_stores(quick):
    outdir, _ = quick
    for name in pp.SPEC_NAMES:
        ds = sweep.open_atlas(outdir / "atlases" / f"{name}-quick.zarr")
        assert int((ds.status == st.NOT_COMPUTED).sum()) == 0, name
        assert int(ds.attrs["lattice_cells"]) == pp.QUICK["cells"]


def test_fig5_draws_the_atlas(quick):
    outdir, records = quick
    cons = sweep.open_atlas(outdir / "atlases" / "paper_fig5_conservative-quick.zarr")
    drv = sweep.open_atlas(outdir / "atlases" / "paper_fig5_driven-quick.zarr")
    panels = records["fig5"].drawn["panels"]
    for case, d in zip(pp.CASES, panels):
        ds = cons if case["gamma"] == 0 else drv
        ref = ds.sel(branch=case["branch"], gamma=case["gamma"], h=case["h"]).transpose("c1", "omega").load()
        ok = ref.status.values == st.OK
        drawn = np.ma.asarray(d.mesh.get_array()).reshape(ref.status.shape)
        assert_array_equal(np.ma.getmaskarray(drawn), ~ok)
        assert_array_equal(drawn.compressed(), ref.max_re_lambda.values[ok])
        assert f"s = {case['branch']:+d}" in d.ax.get_title() or case["gamma"] == 0
        assert f"(Γ, h) = ({case['gamma']:g}, {case['h']:g})" in d.ax.get_title()
    # one colour scale for the three panels, centred at zero
    assert len({id(d.norm) for d in panels}) == 1 and panels[0].norm(0.0) == pytest.approx(0.5)
    # the paper's contrast: branch s = -1 has far more stable states than s = +1
    assert panels[2].stable.sum() > 5 * max(1, panels[1].stable.sum())
    # the traced boundaries are drawn instead of the grid contour: s = -1 has a stability boundary
    assert any(k[0] == "stability" for k in panels[2].traced)


def test_fig3_draws_the_atlas_lines(quick):
    outdir, records = quick
    cons = sweep.open_atlas(outdir / "atlases" / "paper_fig3_conservative-quick.zarr")
    drv = sweep.open_atlas(outdir / "atlases" / "paper_fig3_driven-quick.zarr")
    for case, d in zip(pp.CASES, records["fig3"].drawn["panels"]):
        ds = cons if case["gamma"] == 0 else drv
        ref = ds.sel(branch=case["branch"], gamma=case["gamma"], h=case["h"], c1=pp.PAPER_C1).load()
        ok = ref.status.values == st.OK
        stable = ok & plots.stable_mask(ref.max_re_lambda.values, case["gamma"], case["h"])
        assert_array_equal(d.stable_line.get_ydata(), np.where(stable, ref.power.values, np.nan))
        assert_array_equal(d.unstable_line.get_ydata(), np.where(ok & ~stable, ref.power.values, np.nan))
        assert_array_equal(d.paper_line.get_ydata(), ref.power_paper.values)
        # near onset the numerical branch follows the exact slope, not the paper's
        nu = ref.omega.values - case["branch"] * np.sqrt(max(case["h"] ** 2 - case["gamma"] ** 2, 0.0))
        near = ok & (nu > 0) & (nu < 0.03)
        assert near.any()
        assert_allclose(ref.power.values[near] / nu[near], d.slope, rtol=0.08)


def test_fig4_states_match_the_atlas(quick):
    outdir, records = quick
    rec = records["fig4"]
    drv = sweep.open_atlas(outdir / "atlases" / "paper_fig3_driven-quick.zarr")
    cons = sweep.open_atlas(outdir / "atlases" / "paper_fig3_conservative-quick.zarr")
    kinds = []
    for case, state, row in zip(pp.CASES, rec.drawn["states"], rec.drawn["axes"]):
        ds = cons if case["gamma"] == 0 else drv
        at = ds.sel(branch=case["branch"], gamma=case["gamma"], h=case["h"], c1=pp.PAPER_C1, omega=pp.PAPER_OMEGA,
                    method="nearest")
        assert float(at.omega) == pytest.approx(pp.PAPER_OMEGA, abs=1e-12)
        assert_allclose(state.spectrum.leading.real, float(at.max_re_lambda), rtol=1e-6, atol=1e-9)
        assert_allclose(state.power, float(at.power), rtol=1e-9)
        assert_allclose(row[0].lines[0].get_ydata(), state.psi.real)
        assert_allclose(row[1].lines[0].get_ydata(), state.psi.imag)
        kinds.append(abs(state.spectrum.leading.imag) > plots.IMAG_TOL)
    # the paper's Fig. 4: (a) and (c) oscillatory, (b) exponential instability
    assert kinds == [True, False, True]


def test_fig6_draws_the_simulations(quick):
    import xarray as xr

    outdir, records = quick
    rec = records["fig6"]
    for (label, model), mesh in rec.drawn["meshes"].items():
        ds = rec.drawn["datasets"][(label, model)]
        assert ds.attrs["model"] == model and ds.attrs["omega"] == pp.PAPER_OMEGA and ds.attrs["c1"] == pp.PAPER_C1
        if model == "kg":
            assert ds.attrs["eps"] == pp.EPS
        assert_array_equal(np.asarray(mesh.get_array()).ravel(), ds.amplitude.values.ravel())
        saved = xr.open_zarr(outdir / "simulations" / f"case_{label}_{model}.zarr")
        assert_allclose(saved.amplitude.values, ds.amplitude.values)


def test_extra_figures(quick):
    outdir, records = quick
    rec = records["extra_branches"]
    drv = sweep.open_atlas(outdir / "atlases" / "paper_fig5_driven-quick.zarr")
    for sel, d in zip(rec.drawn["selections"], rec.drawn["panels"]):
        ref = drv.sel(sel).transpose("c1", "omega").load()
        values = np.where(ref.status.values == st.OK, ref.max_re_lambda.values, np.nan)
        assert_array_equal(d.values, values)
        assert f"s = {sel['branch']:+d}" in d.ax.get_title()
    chart = records["extra_chart"].drawn["chart"]
    ref = sweep.open_atlas(outdir / "atlases" / "paper_chart_conservative-quick.zarr")
    assert_array_equal(chart.classes, plots.chart_classes(ref.isel(branch=0, gamma=0, h=0).transpose("c1", "omega")))


def test_fig2_zero_spectrum(quick):
    _, records = quick
    panels = records["fig2"].drawn["panels"]
    # (b): at omega = 0 the bulk lies on Re lambda = -Gamma, the edge pair is -Gamma +- h
    b = panels[1]
    assert_allclose(np.sort(b.edge.real), [-0.09, 0.01], atol=1e-15)
    bulk = b.eigenvalues[np.abs(b.eigenvalues.imag) > 0.1]
    assert_allclose(bulk.real, -0.04, atol=1e-9)


def test_cli_paper_quick_reuses_the_stores(quick):
    outdir, _ = quick
    env = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1")
    before = (outdir / "fig5_heatmaps.png").read_bytes()
    proc = subprocess.run([sys.executable, "-m", "sweep.cli", "paper", str(outdir), "--quick", "--workers", "2"],
                          env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    out = proc.stdout + proc.stderr
    assert out.count("nothing to compute") == len(pp.SPEC_NAMES)
    assert "7 figures" in out
    assert (outdir / "fig5_heatmaps.png").read_bytes() == before  # same atlas, same file


def test_cli_paper_bad_input(tmp_path, capsys):
    assert main(["paper", str(tmp_path / "out"), "--workers", "0"]) == 2
    assert main(["paper", str(tmp_path / "out"), "--workers", "1", "--scheduler", "tcp://127.0.0.1:1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and all(line.startswith("error: ") for line in err)
    assert not (tmp_path / "out").exists()
