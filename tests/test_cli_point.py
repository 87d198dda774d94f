"""``sweep point``: the JSON contract, the plot, and one-line errors with exit code 2."""

import json
import subprocess
import sys

import pytest
from numpy.testing import assert_allclose

from workers.states import solve_point

KEYS = {"status", "power", "max_re_lambda", "leading_eigenvalue", "edge_amplitude", "localization",
        "mode_localization", "power_paper", "newton_iterations", "residual"}


def sweep(*args):
    return subprocess.run([sys.executable, "-m", "sweep.cli", *args], capture_output=True, text=True, timeout=120)


@pytest.mark.parametrize("method", ["phase-locked", "general"])
def test_point_json(method, tmp_path):
    png = tmp_path / "state.png"
    r = sweep("point", "--omega", "0.37", "--c1", "0.6", "--h", "0.05", "--gamma", "0.04", "--branch", "1",
              "--cells", "30", "--method", method, "--json", "--plot", str(png))
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert KEYS <= set(out)
    ref = solve_point(0.37, 0.6, 0.05, 0.04, 1, cells=30)
    assert out["status"] == "ok"
    assert_allclose(out["power"], ref.power, rtol=1e-9)
    assert_allclose(out["leading_eigenvalue"][0], ref.spectrum.leading.real, atol=1e-8)
    assert out["instability"] == "exponential"
    assert png.stat().st_size > 10_000


BAD = [
    (["--omega", "0.3", "--c1", "-0.5"], "`c1` must be positive"),
    (["--omega", "0.3", "--c1", "0"], "`c1` must be positive"),
    (["--omega", "0.3", "--c1", "0.5", "--c2", "0"], "`c2` must be positive"),
    (["--omega", "0.3", "--c1", "0.5", "--cells", "0"], "`cells` must be a positive integer"),
    (["--omega", "0.3", "--c1", "0.5", "--cells", "-3"], "`cells` must be a positive integer"),
    (["--omega", "nan", "--c1", "0.5"], "`omega` must be a finite number"),
    (["--omega", "0.3", "--c1", "nan"], "`c1` must be a finite number"),
    (["--omega", "0.3", "--c1", "0.5", "--branch", "2"], "`branch` must be one of 1, -1"),
    (["--omega", "0.3", "--c1", "0.5", "--method", "magic"], "`method` must be one of"),
    (["--omega", "0.3", "--c1", "0.5", "--boundary", "periodic"], "`boundary` must be one of"),
    (["--omega", "-0.1", "--c1", "0.5"], "`omega` must be above the onset"),
    (["--omega", "0.02", "--c1", "0.5", "--h", "0.05", "--gamma", "0.04"], "`omega` must be above the onset"),
    (["--omega", "0.3", "--c1", "1.5"], "`c1` must be below `c2`"),
    (["--omega", "0.3", "--c1", "0.5", "--h", "0.01", "--gamma", "0.04"], "`h` must satisfy |h| >= gamma"),
    (["--omega", "zero", "--c1", "0.5"], "--omega"),
    (["--c1", "0.5"], "--omega"),
]


@pytest.mark.parametrize("args,message", BAD)
def test_bad_input_is_one_line_and_exit_2(args, message, tmp_path):
    png = tmp_path / "x.png"
    r = sweep("point", *args, "--plot", str(png))
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0], r.stderr
    assert "Traceback" not in r.stderr
    assert not png.exists()


def test_point_json_reports_the_verdict_and_the_rate_on_each_lattice():
    """(0.13, 0.6) conservative: unstable on 50 cells, its rate falls by about half per doubling (PHYSICS.md
    section 5): each reported rate is the state's own on that lattice (solve_point, computed here)."""
    r = sweep("point", "--omega", "0.13", "--c1", "0.6", "--json")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert "power_onset_slope" not in out  # it was slope x nu, a power
    assert_allclose(out["power_onset_law"], (0.6**2 + 1) / (1 - 0.6**2) * 0.13, rtol=1e-12)
    assert [g["cells"] for g in out["growth_rates"]] == [50, 100, 200]
    for g in out["growth_rates"]:
        assert_allclose(g["max_re_lambda"], solve_point(0.13, 0.6, 0.0, 0.0, 1, cells=g["cells"]).spectrum.leading.real,
                        rtol=1e-9)
    rates = [g["max_re_lambda"] for g in out["growth_rates"]]
    assert rates[2] / rates[1] < 0.6 and out["verdict"] == "finite_size"
    # a stable state needs no larger lattice
    out = json.loads(sweep("point", "--omega", "0.1", "--c1", "0.6", "--h", "0.05", "--gamma", "0.04", "--branch",
                           "-1", "--json").stdout)
    assert out["verdict"] == "stable" and [g["cells"] for g in out["growth_rates"]] == [50]
    assert out["max_re_lambda"] <= out["stability_tolerance"]
