"""The figures of ``sweep plot``: what is handed to matplotlib is the atlas's ``ds.sel(...)``.

Two small atlases are made by the campaign engine (``sweep.run``, an in-process dask client), one
driven-damped with both branches and both signs of h, one conservative; every test reads them back
with ``sweep.open_atlas`` and compares the arrays on the artists with its own selection.
"""

from __future__ import annotations

import numpy as np
import pytest
from matplotlib.colors import SymLogNorm
from numpy.testing import assert_allclose, assert_array_equal

import sweep
from sweep import plots
from sweep.cli import main
from sweep.errors import InputError
from workers import closed_forms as cf
from workers import status as st
from workers import verdict as vd
from workers.lattice import linearization_dense, make_lattice

C1 = [0.3, 0.45, 0.6, 0.75]
OMEGA = {"start": -0.1, "stop": 0.6, "num": 15}  # step 0.05: omega = 0.35 and 0.4 on the grid


def _spec(store, method="phase-locked", c1=C1, **grid) -> dict:
    return {"lattice": {"cells": 14, "c2": 1.0, "boundary": "paper"},
            "grid": {"omega": OMEGA, "c1": c1, **grid},
            "solver": {"method": method, "tol": 1e-10, "max_iter": 30},
            "run": {"store": str(store), "c1_per_unit": 2}}


@pytest.fixture(scope="module")
def atlases(tmp_path_factory):
    from distributed import Client

    tmp = tmp_path_factory.mktemp("atlases")
    with Client(processes=False, n_workers=1, threads_per_worker=2, dashboard_address=":0") as client:
        driven = sweep.run(_spec(tmp / "driven.zarr", h=[-0.05, 0.05], gamma=[0.04], branch=[1, -1]),
                           client=client, progress=False)
        cons = sweep.run(_spec(tmp / "cons.zarr", h=[0.0], gamma=[0.0], branch=[1]), client=client, progress=False)
        # the general path, where h enters F itself (on the phase-locked path only chi = sqrt(h^2 - Gamma^2) does)
        general = sweep.run(_spec(tmp / "general.zarr", method="general", c1=[0.3, 0.6], h=[-0.05, 0.05],
                                  gamma=[0.04], branch=[1, -1]), client=client, progress=False)
    return {"driven": sweep.open_atlas(driven), "cons": sweep.open_atlas(cons), "general": sweep.open_atlas(general),
            "paths": (driven, cons)}


def _flat(mesh) -> np.ma.MaskedArray:
    return np.ma.asarray(mesh.get_array())


# --------------------------------------------------------------------------- classification helpers
def test_stability_tolerance_is_strict_for_driven_and_inclusive_for_conservative():
    m = np.array([-1e-3, 0.0, 1e-6, 2e-6, np.nan])
    assert_array_equal(plots.stable_mask(m, 0.04, 0.05, tol=1e-6), [True, True, False, False, False])
    assert_array_equal(plots.stable_mask(m, 0.0, 0.0, tol=1e-6), [True, True, True, False, False])
    assert_array_equal(plots.unstable_mask(m, 0.0, 0.0, tol=1e-6), [False, False, False, True, False])


def test_existence_boundary_is_onset_and_band_edge():
    c1 = np.array([0.2, 0.6])
    w0, w1 = plots.existence_boundary(c1, c2=1.0, h=0.05, gamma=0.04, branch=-1)
    assert_allclose(w0, [-0.03, -0.03], atol=1e-15)
    assert_allclose(w1, [-0.03 + 0.8, -0.03 + 0.4], atol=1e-15)


def test_select_names_the_allowed_values(atlases):
    ds = atlases["driven"]
    with pytest.raises(InputError, match=r"`h` must be given"):
        plots.select(ds, branch=1, gamma=0.04)
    with pytest.raises(InputError, match=r"`h` = 0.07 is not in the atlas \(allowed: \[-0.05, 0.05\]\)"):
        plots.select(ds, branch=1, gamma=0.04, h=0.07)
    sl = plots.select(atlases["cons"])  # single-valued dims may be left out
    assert sl.max_re_lambda.dims == ("c1", "omega")


# --------------------------------------------------------------------------- heatmap (Fig. 5)
@pytest.mark.parametrize("branch,h", [(1, 0.05), (-1, -0.05), (-1, 0.05)])
def test_heatmap_draws_the_atlas_slice(atlases, branch, h):
    ds = atlases["driven"]
    d = plots.plot_heatmap(ds, branch=branch, gamma=0.04, h=h)
    ref = ds.sel(branch=branch, gamma=0.04, h=h).transpose("c1", "omega").load()
    ok = ref.status.values == st.OK
    drawn = _flat(d.mesh).reshape(ref.max_re_lambda.shape)
    assert_array_equal(np.ma.getmaskarray(drawn), ~ok)  # no state: transparent over the grey layer
    assert_array_equal(drawn.compressed(), ref.max_re_lambda.values[ok])
    # the grey layer: light below onset, darker for any other status, nothing where there is a state
    layer = _flat(d.status_mesh).reshape(ref.status.shape)
    assert_array_equal(np.ma.getmaskarray(layer), ok)
    assert_array_equal(layer.filled(-1), np.where(ok, -1, np.where(ref.status.values == st.BELOW_ONSET, 0, 1)))
    assert (ref.status.values == st.BELOW_ONSET).any()
    # the colour scale is centred at zero
    assert d.norm(0.0) == pytest.approx(0.5)
    assert isinstance(d.norm, SymLogNorm)
    # hatching: finite-size and unresolved instabilities from the verdict, delocalized states from localization
    m = ref.max_re_lambda.values
    assert_array_equal(d.hatched["finite_size"], ok & (ref.verdict.values == vd.FINITE_SIZE))
    assert_array_equal(d.hatched["unresolved"], ok & (ref.verdict.values == vd.UNRESOLVED))
    assert_array_equal(d.stable, ref.verdict.values == vd.STABLE)  # the figure's tolerance is the verdict's
    assert_array_equal(d.hatched["delocalized"], ok & (ref.localization.values < 0.5))
    assert_array_equal(d.stable, ok & (m < plots.STABILITY_TOL))
    # the analytic existence region: omega = s chi and omega = s chi + (c2 - c1)
    chi = np.sqrt(0.05**2 - 0.04**2)
    x, y = d.boundary["onset"].get_data()
    assert_allclose(x, branch * chi, atol=1e-15)
    x, y = d.boundary["band"].get_data()
    assert_allclose(x, branch * chi + (1.0 - y), atol=1e-14)
    assert f"s = {branch:+d}" in d.ax.get_title()


def test_sign_of_h_is_not_physics_on_the_figures(atlases):
    """PHYSICS.md section 3: the heatmap at -h is the heatmap at +h on the same branch.

    On an atlas of the general path: on the phase-locked one this holds by construction.
    """
    ds = atlases["general"]
    for branch in (1, -1):
        a = plots.plot_heatmap(ds, branch=branch, gamma=0.04, h=0.05).values
        b = plots.plot_heatmap(ds, branch=branch, gamma=0.04, h=-0.05).values
        assert np.isfinite(a).sum() > 10
        assert_allclose(a, b, rtol=0, atol=1e-8, equal_nan=True)
        # the atlas itself: i psi(h) solves at -h, so |psi_1| and the power agree, and the statuses
        sel = [ds.sel(branch=branch, gamma=0.04, h=hh) for hh in (0.05, -0.05)]
        assert_array_equal(sel[0].status.values, sel[1].status.values)
        assert_allclose(sel[0].edge_amplitude.values, sel[1].edge_amplitude.values, atol=1e-9, equal_nan=True)
    # while the branch does matter
    ds = atlases["driven"]
    a = plots.plot_heatmap(ds, branch=1, gamma=0.04, h=0.05)
    b = plots.plot_heatmap(ds, branch=-1, gamma=0.04, h=0.05)
    assert a.stable.sum() < b.stable.sum()


def test_heatmap_figure_shares_one_scale_and_labels_branches(atlases):
    cons, drv = atlases["cons"], atlases["driven"]
    fig, drawn = plots.heatmap_figure([(cons, {}), (drv, dict(branch=1, h=0.05)), (drv, dict(branch=-1, h=-0.05))],
                                      labels="abc")
    assert len({id(d.norm) for d in drawn}) == 1
    half = max(np.nanmax(np.abs(d.values)) for d in drawn)
    assert drawn[0].norm.vmax == pytest.approx(half)
    titles = [d.ax.get_title() for d in drawn]
    assert titles[0].startswith("(a) conservative") and "s = +1, (Γ, h) = (0.04, 0.05)" in titles[1]
    assert "s = -1, (Γ, h) = (0.04, -0.05)" in titles[2]
    assert "sign of h is not physics" in fig._supxlabel.get_text()


def test_heatmap_over_nu(atlases):
    ds = atlases["driven"]
    d = plots.plot_heatmap(ds, branch=-1, gamma=0.04, h=0.05, x="nu")
    assert_allclose(d.x, ds.omega.values + np.sqrt(0.05**2 - 0.04**2))
    assert_allclose(d.boundary["onset"].get_xdata(), 0.0, atol=1e-15)


# --------------------------------------------------------------------------- power line (Fig. 3)
@pytest.mark.parametrize("which,sel", [("cons", dict(branch=1, gamma=0.0, h=0.0, c1=0.6)),
                                       ("driven", dict(branch=1, gamma=0.04, h=0.05, c1=0.6)),
                                       ("driven", dict(branch=-1, gamma=0.04, h=-0.05, c1=0.45))])
def test_power_line_draws_the_atlas_line(atlases, which, sel):
    ds = atlases[which]
    d = plots.plot_power(ds, **sel)
    ref = ds.sel(sel).load()
    ok = ref.status.values == st.OK
    m = ref.max_re_lambda.values
    conservative = which == "cons"
    stable = ok & ((m <= 1e-6) if conservative else (m < 1e-6))
    x, y = d.stable_line.get_data()
    assert_array_equal(x, ref.omega.values)
    assert_array_equal(y, np.where(stable, ref.power.values, np.nan))
    assert_array_equal(d.unstable_line.get_ydata(), np.where(ok & ~stable, ref.power.values, np.nan))
    assert_array_equal(d.paper_line.get_ydata(), ref.power_paper.values)
    assert_array_equal(d.finite_size, ok & ~stable & (ref.verdict.values == vd.FINITE_SIZE))
    assert d.stable_line.get_color() != d.unstable_line.get_color()
    assert d.paper_line.get_linestyle() == "--"
    # the exact onset slope (c1^2 + c2^2) / (c2^2 - c1^2), not the paper's c2^2 / (c2^2 - c1^2)
    c1 = sel["c1"]
    x, y = d.slope_line.get_data()
    w0 = cf.onset_omega(sel["h"], sel["gamma"], sel["branch"])
    assert_allclose(y, (c1**2 + 1) / (1 - c1**2) * (x - w0), atol=1e-14)
    assert np.isfinite(y).all() and ok.any()


def test_power_line_is_red_where_the_atlas_is_unstable(atlases):
    """The s = +1 branch at c1 = 0.6 is unstable (a real eigenvalue) at omega = 0.35 (the paper's Fig. 4b)."""
    ds = atlases["driven"]
    d = plots.plot_power(ds, branch=1, gamma=0.04, h=0.05, c1=0.6)
    i = int(np.argmin(np.abs(ds.omega.values - 0.35)))
    assert np.isnan(d.stable_line.get_ydata()[i]) and np.isfinite(d.unstable_line.get_ydata()[i])


# --------------------------------------------------------------------------- zero-state spectrum (Fig. 2)
def test_zero_spectrum_draws_the_finite_lattice_and_the_closed_forms():
    d = plots.plot_zero_spectrum(omega=0.0, c1=0.6, h=0.05, gamma=0.04, cells=12)
    lat = make_lattice(12, 0.6, 1.0)
    lam = np.linalg.eigvals(linearization_dense(np.zeros(2 * lat.sites), lat, 0.0, 0.04, 0.05))
    dots = d.ax.lines[4]  # 4 band lines, then the lattice eigenvalues, then the edge eigenvalues
    assert_allclose(np.sort_complex(dots.get_xdata() + 1j * dots.get_ydata()), np.sort_complex(lam))
    circles = d.ax.lines[5]
    assert_allclose(circles.get_xdata(), [-0.04 + 0.05, -0.04 - 0.05])
    for band, line in zip(cf.essential_spectrum(0.0, 0.6, 1.0, 0.05, 0.04), d.ax.lines[:4]):
        assert_allclose(line.get_xdata(), band.real)
        assert_allclose(line.get_ydata(), band.imag)
    # physics: the finite lattice has the edge pair of eq:edge_eigs_zero (one unstable: below onset)
    for mu in d.edge:
        assert np.min(np.abs(lam - mu)) < 1e-8


# --------------------------------------------------------------------------- the conservative chart
def test_chart_classes_from_the_atlas(atlases):
    ds = atlases["cons"]
    d = plots.plot_stability_chart(ds)
    ref = ds.sel(branch=1, gamma=0.0, h=0.0).transpose("c1", "omega").load()
    ok = ref.status.values == st.OK
    m, im = ref.max_re_lambda.values, ref.leading_imag.values
    expect = np.where(~ok, 0, np.where(m <= 1e-6, 1, np.where(im > 1e-6, 2, 3)))
    assert_array_equal(d.classes, expect)
    assert_array_equal(np.asarray(d.mesh.get_array()).reshape(expect.shape), expect)
    assert_allclose(d.nu, ref.omega.values)  # conservative: nu = omega
    assert {1, 2} <= set(np.unique(expect))


# --------------------------------------------------------------------------- files and the CLI
def test_save_is_deterministic_and_checks_the_suffix(atlases, tmp_path):
    sizes = []
    for name in ("a.png", "b.png", "c.pdf", "d.pdf"):
        fig, _ = plots.heatmap_figure([(atlases["cons"], {})])
        plots.save_figure(fig, tmp_path / name)
        sizes.append((tmp_path / name).read_bytes())
    assert sizes[0] == sizes[1] and len(sizes[0]) > 10_000
    assert sizes[2] == sizes[3] and sizes[2].startswith(b"%PDF")
    with pytest.raises(InputError, match="png or .pdf"):
        plots.save_figure(fig, tmp_path / "x.svg")


@pytest.mark.parametrize("args", [
    ["--kind", "heatmap", "--branch", "-1", "--gamma", "0.04", "--h", "0.05"],
    ["--kind", "heatmap", "--branch", "1", "--h", "-0.05", "--x", "nu", "--scale", "linear"],
    ["--kind", "branches", "--h", "0.05"],
    ["--kind", "power", "--branch", "-1", "--h", "-0.05", "--c1", "0.6"],
    ["--kind", "state", "--branch", "1", "--h", "0.05", "--c1", "0.6", "--omega", "0.35"],
])
def test_cli_plot_writes_png_and_pdf(atlases, tmp_path, args, capsys):
    store = atlases["paths"][0]
    for suffix in (".png", ".pdf"):
        out = tmp_path / f"fig{suffix}"
        assert main(["plot", str(store), *args, "-o", str(out)]) == 0
        assert out.stat().st_size > 5_000


def test_cli_plot_conservative_default_and_chart(atlases, tmp_path):
    store = atlases["paths"][1]
    assert main(["plot", str(store), "-o", str(tmp_path / "h.png")]) == 0  # heatmap: every dim has one value
    assert main(["plot", str(store), "--kind", "chart", "-o", str(tmp_path / "c.png")]) == 0
    assert (tmp_path / "h.png").stat().st_size > 5_000 and (tmp_path / "c.png").stat().st_size > 5_000


@pytest.mark.parametrize("args,message", [
    (["--kind", "heatmap", "--branch", "1", "--gamma", "0.04"], "`h` must be given"),
    (["--kind", "heatmap", "--branch", "2", "--h", "0.05"], "`branch` = 2 is not in the atlas"),
    (["--kind", "surface"], "`--kind` must be one of"),
    (["--kind", "spacetime"], "does not apply to an atlas"),
    (["--kind", "state", "--branch", "1", "--h", "0.05"], "needs `--omega` and `--c1`"),
    (["--kind", "power", "--branch", "1", "--h", "0.05"], "`c1` must be given: the atlas has c1 = [0.3, 0.45"),
    (["--kind", "power", "--branch", "1", "--h", "0.05", "--c1", "0.5"], "`c1` = 0.5 is not in the atlas"),
])
def test_cli_plot_bad_input_exits_2_with_one_line(atlases, tmp_path, capsys, args, message):
    out = tmp_path / "x.png"
    assert main(["plot", str(atlases["paths"][0]), *args, "-o", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1
    assert not out.exists()


def test_cli_plot_bad_paths(tmp_path, capsys):
    assert main(["plot", str(tmp_path / "missing.zarr"), "-o", str(tmp_path / "x.png")]) == 2
    assert main(["plot", str(tmp_path), "-o", str(tmp_path / "x.svg")]) == 2
    assert "must end in .png or .pdf" in capsys.readouterr().err


def test_cli_plot_spacetime_of_a_simulation(tmp_path):
    from sweep.simulate import save_dataset, simulate

    ds = simulate(model="reduced", omega=0.37, c1=0.6, h=0.05, gamma=0.04, branch=1, cells=8, T=2.0, samples=5)
    save_dataset(ds, tmp_path / "run.nc")
    out = tmp_path / "run.png"
    assert main(["plot", str(tmp_path / "run.nc"), "-o", str(out)]) == 0
    assert out.stat().st_size > 5_000
