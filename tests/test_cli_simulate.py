"""``sweep simulate``: outputs, JSON summary, the xarray contract, and one-line errors with exit code 2."""

from __future__ import annotations

import json

import numpy as np
import pytest
import xarray as xr

from sweep.cli import main

BASE = ["simulate", "--omega", "0.37", "--c1", "0.6", "--h", "0.05", "--gamma", "0.04", "--branch", "1",
        "--cells", "6", "--no-progress"]


def test_reduced_run_writes_netcdf_plot_and_json(tmp_path, capsys):
    out, png = tmp_path / "run.nc", tmp_path / "run.png"
    code = main(BASE + ["--T", "40", "--amplitude", "1e-6", "--samples", "81", "--out", str(out),
                        "--plot", str(png), "--json"])
    assert code == 0
    info = json.loads(capsys.readouterr().out)
    lam = info["leading_eigenvalue"]
    assert lam[0] > 0.1 and lam[1] == 0.0
    assert info["growth_rate_fitted"] == pytest.approx(lam[0], rel=0.05)
    assert 0 < info["localization_end"] <= 1 and info["edge_amplitude_end"] > 0
    assert png.stat().st_size > 1000 and png.read_bytes()[:4] == b"\x89PNG"
    with xr.open_dataset(out) as ds:
        assert ds["amplitude"].dims == ("T", "site")
        assert ds.sizes == {"T": 81, "site": 11}
        np.testing.assert_allclose(ds["T"].values, np.linspace(0, 40, 81))
        np.testing.assert_allclose(ds["power"].values, (ds["amplitude"] ** 2).sum("site").values, rtol=1e-12)
        assert ds.attrs["model"] == "reduced" and ds.attrs["omega"] == 0.37 and ds.attrs["branch"] == 1
        assert ds.attrs["command"].startswith("sweep simulate")
        assert "git_revision" in ds.attrs and "numpy_version" in ds.attrs


def test_kg_run_writes_zarr_in_reduced_units(tmp_path, capsys):
    out = tmp_path / "run.zarr"
    code = main(BASE + ["--model", "kg", "--eps", "0.1", "--T", "5", "--samples", "11", "--out", str(out), "--json"])
    assert code == 0
    info = json.loads(capsys.readouterr().out)
    assert info["model"] == "kg" and info["t_end"] == pytest.approx(2 * 5 / 0.1**2)
    ds = xr.open_zarr(out)
    assert ds["amplitude"].dims == ("T", "site") and ds["u"].dims == ("T", "site")
    np.testing.assert_allclose(ds["t"].values, 2 * ds["T"].values / 0.1**2, rtol=1e-12)
    # amplitude is the envelope of u divided by 2 sqrt(2) eps: at T = 0 it is |psi(0)| up to O(eps^2)
    psi0 = ds["psi_real"].values[0] + 1j * ds["psi_imag"].values[0]
    np.testing.assert_allclose(ds["u"].values[0], 2 * np.sqrt(2) * 0.1 * psi0.real, atol=1e-15)
    stationary = np.abs(ds["stationary_real"].values + 1j * ds["stationary_imag"].values)
    assert np.max(np.abs(ds["amplitude"].values[0] - stationary)) < 0.01 * stationary.max()


@pytest.mark.parametrize(
    "extra, field",
    [
        (["--model", "schrodinger"], "model"),
        (["--perturb", "kick"], "perturb"),
        (["--c1", "1.5"], "c1"),
        (["--c1", "-0.1"], "c1"),
        (["--gamma", "-1"], "gamma"),
        (["--branch", "2"], "branch"),
        (["--boundary", "ring"], "boundary"),
        (["--method", "magic"], "method"),
        (["--T", "0"], "T"),
        (["--T", "soon"], "--T"),
        (["--eps", "0"], "eps"),
        (["--amplitude", "-1e-3"], "amplitude"),
        (["--samples", "1"], "samples"),
        (["--seed", "-4"], "seed"),
        (["--integrator", "euler"], "integrator"),
        (["--dt", "0.5"], "dt"),
        (["--model", "kg", "--dt", "2"], "dt"),
        (["--model", "kg", "--integrator", "rk4"], "integrator"),
        (["--out", "run.csv"], "out"),
        (["--plot", "run.gif"], "plot"),
        (["--out", "no/such/dir/run.nc"], "out"),
        (["--omega", "-0.2"], "no edge state"),
        (["--h", "0.01"], "h"),
    ],
)
def test_bad_input_exits_2_with_one_line(extra, field, capsys):
    args = list(BASE) + ["--T", "1"]
    for i in range(0, len(extra), 2):  # later values override the base ones
        if extra[i] in args:
            args[args.index(extra[i]) + 1] = extra[i + 1]
        else:
            args += extra[i: i + 2]
    assert main(args) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("error:")
    assert field in err


def test_simulate_api_rejects_bad_input_as_value_error():
    from sweep.simulate import simulate

    with pytest.raises(ValueError, match="`samples`"):
        simulate(omega=0.37, c1=0.6, samples=0, cells=4)


def test_plot_spacetime_returns_the_artist_on_the_given_axes(tmp_path):
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    from sweep.plot_dynamics import plot_spacetime, save_spacetime
    from sweep.simulate import simulate

    ds = simulate(omega=0.37, c1=0.6, cells=4, T=2.0, samples=5)
    fig = Figure()
    ax = fig.subplots()
    mesh = plot_spacetime(ds, ax=ax, vmax=2.0, title="panel")
    assert mesh.axes is ax and ax.get_title() == "panel"
    assert mesh.get_clim() == (0.0, 2.0)
    np.testing.assert_allclose(mesh.get_array().reshape(5, 7), ds["amplitude"].values)
    save_spacetime(ds, tmp_path / "s.pdf")
    assert (tmp_path / "s.pdf").read_bytes()[:4] == b"%PDF"


@pytest.mark.parametrize("model", ["reduced", "kg"])
def test_open_boundary_and_branch_minus_one(model):
    from sweep.simulate import simulate

    ds = simulate(model=model, omega=0.2, c1=0.4, h=-0.05, gamma=0.04, branch=-1, cells=4, boundary="open",
                  eps=0.05, T=2.0, samples=3, amplitude=1e-4)
    assert ds.sizes["site"] == 8 and ds.attrs["boundary"] == "open"
    # a stable state (max Re lambda < 0): the perturbation does not grow
    assert ds.attrs["leading_eigenvalue_real"] < 0
    key = "perturbation" if model == "kg" else "deviation"
    assert float(ds[key][-1]) < 1.5e-4
