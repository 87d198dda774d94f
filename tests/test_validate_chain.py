"""Validation campaigns (``sweep validate``): the sample, the chain's growth rates against eps^2 lambda / 2 with lambda
computed here independently of ``workers``, the group read by bare xarray, the confusion matrix, bad input.

A real LocalCluster (processes) computes a small atlas (10 cells, both branches, Gamma = 0.04, h = 0.05) and its
validation; the chains are short (T = 30 at eps = 0.02: t = 1.5e5 on 19 sites).
"""

from __future__ import annotations

import json
import math
import os

import numpy as np
import pytest
import xarray as xr

from sweep.cli import main
from sweep.validation import STRATA_VERDICTS, sample_points
from workers import validation as wv
from workers import verdict as vd

CELLS = 10
SPEC = {"lattice": {"cells": CELLS, "c2": 1.0, "boundary": "paper"},
        "grid": {"omega": [0.25, 0.37], "c1": [0.5, 0.6], "h": [0.05], "gamma": [0.04], "branch": [1, -1]},
        "run": {"store": "PLACEHOLDER"}}
T_RUN = 30.0


# ---------------------------------------------------------------- the reduced eigenvalue, independently of workers
def independent_lambda(omega: float, c1: float, h: float, gamma: float, branch: int, cells: int, c2: float = 1.0):
    """max Re lambda (and its Im) of the phase-locked state, from scratch: the real state phi of
    K phi + phi^3 - nu phi = 0 by Newton continued in nu from the onset profile (PHYSICS.md sections 2, 7),
    psi = zeta phi, and the linearization of dpsi/dT = -i F(psi) (eq:ssh-pddnls) by central differences."""
    m = 2 * cells - 1
    kappa = np.array([c1 if j % 2 == 0 else c2 for j in range(m - 1)])
    K = np.diag(kappa, 1) + np.diag(kappa, -1)
    chi = math.sqrt(h * h - gamma * gamma)
    nu = omega - branch * chi
    rho = -c1 / c2
    nu0 = 2e-3
    phi = np.zeros(m)
    phi[0::2] = math.sqrt(nu0 * (1 + rho * rho)) * rho ** np.arange(cells)
    for nu_k in np.linspace(nu0, nu, 60):
        for _ in range(30):
            g = K @ phi + phi**3 - nu_k * phi
            step = np.linalg.solve(K + np.diag(3 * phi**2) - nu_k * np.eye(m), g)
            phi -= step
            if np.max(np.abs(step)) < 1e-13:
                break
    assert np.max(np.abs(K @ phi + phi**3 - nu * phi)) < 1e-10 and np.sum(phi**2) > 1e-3
    zeta = np.conj(np.sqrt((branch * chi + 1j * gamma) / h))
    psi = zeta * phi

    def rhs(x):
        p = x[:m] + 1j * x[m:]
        f = K @ p + np.abs(p) ** 2 * p - (omega + 1j * gamma) * p + h * np.conj(p)
        d = -1j * f
        return np.concatenate([d.real, d.imag])

    x0 = np.concatenate([psi.real, psi.imag])
    assert np.max(np.abs(rhs(x0))) < 1e-9  # a stationary state of the driven-damped lattice
    step = 1e-6
    L = np.empty((2 * m, 2 * m))
    for j in range(2 * m):
        e = np.zeros(2 * m)
        e[j] = step
        L[:, j] = (rhs(x0 + e) - rhs(x0 - e)) / (2 * step)
    lam = np.linalg.eigvals(L)
    k = int(np.argmax(lam.real))
    return float(lam[k].real), float(abs(lam[k].imag))


# ---------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def client():
    from distributed import Client

    from sweep.runner import make_local_cluster

    cluster = make_local_cluster(2, dashboard_address=None)
    c = Client(cluster)
    yield c
    c.close()
    cluster.close()


@pytest.fixture(scope="module")
def atlas(tmp_path_factory, client):
    from sweep.runner import run_campaign

    path = tmp_path_factory.mktemp("validate") / "atlas.zarr"
    spec = json.loads(json.dumps(SPEC))
    spec["run"]["store"] = str(path)
    run_campaign(spec, client=client, progress=False, say=None)
    return path


@pytest.fixture(scope="module")
def validated(atlas, client):
    from sweep.runner import run_validation

    result = run_validation(atlas, size=6, seed=3, eps=[0.02], T=T_RUN, client=client, say=None)
    assert result.units_failed == 0
    return atlas


def snapshot(path) -> dict[str, tuple[int, int]]:
    out = {}
    for root, _, files in os.walk(path):
        for f in files:
            p = os.path.join(root, f)
            st = os.stat(p)
            out[os.path.relpath(p, path)] = (st.st_size, st.st_mtime_ns)
    return out


# ---------------------------------------------------------------- the sample (no cluster)
def test_sample_is_stratified_equal_shares_and_seeded():
    rng = np.random.default_rng(1)
    verdict = rng.choice([vd.STABLE, vd.UNSTABLE, vd.NO_STATE], size=(2, 1, 2, 30, 40), p=[0.5, 0.3, 0.2])
    verdict[1, ..., :2, :3] = vd.FINITE_SIZE  # a small stratum: 2 x 2 x 3 = 12 points on branch index 1
    flat, strata = sample_points(verdict, [1, -1], 100, seed=7)
    assert len(set(flat.tolist())) == 100  # without replacement
    codes = verdict.reshape(-1)[flat]
    assert set(codes.tolist()) <= set(STRATA_VERDICTS)  # never a point without a state
    branch_index = np.unravel_index(flat, verdict.shape)[0]
    np.testing.assert_array_equal(strata, branch_index * 10 + codes)
    counts = {(int(b), int(c)): int(((branch_index == b) & (codes == c)).sum()) for b, c in zip(branch_index, codes)}
    # five strata: (0, stable), (0, unstable), (1, stable), (1, unstable), (1, finite_size) of 12 points;
    # 100 / 5 = 20 each, the small one gives its 12 and the other four share the 8 left: 22 each
    assert counts[(1, vd.FINITE_SIZE)] == 12
    assert sorted(v for k, v in counts.items() if k != (1, vd.FINITE_SIZE)) == [22, 22, 22, 22]
    again, _ = sample_points(verdict, [1, -1], 100, seed=7)
    np.testing.assert_array_equal(flat, again)
    other, _ = sample_points(verdict, [1, -1], 100, seed=8)
    assert set(other.tolist()) != set(flat.tolist())
    everything, _ = sample_points(verdict, [1, -1], 10**6, seed=0)
    assert everything.size == int(np.isin(verdict, STRATA_VERDICTS).sum())


def test_criterion_order():
    assert wv.classify(25.0, 30.0, 0.5, 0.5) == wv.GROWS  # three e-foldings: grows, whatever the power did
    assert wv.classify(float("inf"), float("nan"), 1.0, 1.0) == wv.GROWS  # blew up
    assert wv.classify(1.0, 0.2, 0.01, 0.0) == wv.PERSISTS
    assert wv.classify(1.5, 1.5, 0.2, 0.0) == wv.LOST  # no growth, but the power drifted away
    assert wv.classify(1.5, 1.5, 0.01, 0.2) == wv.LOST  # no growth, but it delocalized
    assert wv.classify(8.0, 6.0, 0.01, 0.0) == wv.UNRESOLVED  # grows, but too slowly to settle in T


# ---------------------------------------------------------------- the chain against the reduced model
@pytest.mark.slow  # the validated fixture: an atlas and chain runs, 1-2 min
def test_chain_growth_rates_agree_with_eps2_lambda_over_2(validated):
    val = xr.open_zarr(validated, group="validation").load()  # bare xarray reads the group
    assert val.sizes["sample"] == 6 and val.sizes["eps"] == 1 and float(val.eps[0]) == 0.02
    assert (val.chain_verdict.values != wv.NOT_COMPUTED).all()
    eps = 0.02
    checked = 0
    for i in range(val.sizes["sample"]):
        p = val.isel(sample=i, eps=0)
        lam, imag = independent_lambda(float(p.omega), float(p.c1), float(p.h), float(p.gamma), int(p.branch), CELLS)
        # the task's recomputed reduced rate and the atlas's agree with the independent one
        assert abs(float(p.reduced_rate) - lam) < 1e-7
        assert abs(float(p.atlas_max_re_lambda) - lam) < 1e-7
        if int(p.reduced_verdict) == vd.UNSTABLE and lam > 0.05 and imag < 1e-6:
            # clearly unstable, exponential: at least 2 e-foldings fit within T
            assert int(p.chain_verdict) == wv.GROWS
            assert float(p.fit_T_end) - float(p.fit_T_start) > 2.0 / lam
            assert abs(float(p.chain_rate) / (0.5 * eps * eps * lam) - 1) < 0.05
            assert abs(float(p.chain_lambda) / lam - 1) < 0.05
            checked += 1
        if int(p.reduced_verdict) == vd.STABLE and lam < -0.01:
            # a stable state: the perturbation does not grow over T (it decays at about eps^2 Re lambda / 2)
            assert int(p.chain_verdict) == wv.PERSISTS
            assert float(p.trend_factor) < 1.0
            assert float(p.T_run) == pytest.approx(T_RUN, rel=0.01)
    assert checked >= 2  # the branch s = +1 points of this atlas are all clearly unstable (real lambda ~ 0.1)


@pytest.mark.slow  # the validated fixture: an atlas and chain runs, 1-2 min
def test_show_validation_prints_the_confusion_matrix(validated, capsys):
    val = xr.open_zarr(validated, group="validation").load()
    assert main(["show", "--validation", str(validated), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    rows = {(r["branch"], r["eps"], r["reduced"]): r for r in doc["rows"]}
    names = {v: k for k, v in wv.CHAIN_FLAGS.items()}
    for b, rv, cv in zip(val.branch.values, val.reduced_verdict.values, val.chain_verdict.values[:, 0]):
        rows[(int(b), 0.02, vd.NAMES[int(rv)])][names[int(cv)]] -= 1
    assert all(r[c] == 0 for r in rows.values() for c in wv.CHAIN_FLAGS)  # every count accounted for
    assert main(["show", "--validation", str(validated)]) == 0
    text = capsys.readouterr().out
    assert "branch +1, eps 0.02" in text and "branch -1, eps 0.02" in text


@pytest.mark.slow  # the validated fixture: an atlas and chain runs, 1-2 min
def test_plot_validation_draws_the_sample_over_the_heatmap(validated, tmp_path):
    from sweep import store as st_store
    from sweep.plot_validation import validation_figure

    out = tmp_path / "val.png"
    assert main(["plot", str(validated), "--kind", "validation", "--branch", "1", "--dpi", "50", "-o", str(out)]) == 0
    assert out.stat().st_size > 5_000
    ds = st_store.open_dataset(validated)
    val = st_store.open_validation(validated)
    _, drawn = validation_figure(ds, val, branch=-1)
    pts = drawn.points[0.02]
    mine = val.branch.values == -1
    np.testing.assert_array_equal(np.sort(pts["omega"]), np.sort(val.omega.values[mine]))
    np.testing.assert_array_equal(np.sort(pts["c1"]), np.sort(val.c1.values[mine]))


@pytest.mark.slow  # the validated fixture: an atlas and chain runs, 1-2 min
def test_rerun_with_the_same_options_runs_nothing(validated, client):
    from sweep.runner import run_validation

    before = snapshot(validated / "validation")
    result = run_validation(validated, size=6, seed=3, eps=[0.02], T=T_RUN, client=client, say=None)
    assert result.units_already_done == result.units_total == 6 and result.units_computed == 0
    assert snapshot(validated / "validation") == before


@pytest.mark.parametrize("argv, field", [
    (["--eps", "0"], "--eps"), (["--eps", "0.9"], "--eps"), (["--eps", "0.02", "--eps", "0.02"], "--eps"),
    (["--size", "0"], "--size"), (["--seed", "-1"], "--seed"), (["--T", "-5"], "--T"),
    (["--amplitude", "0.5"], "--amplitude"), (["--series", "3"], "--series"), (["--eps", "abc"], "--eps"),
    (["--seed", "4"], "--seed"),  # another sample on a validated atlas: refused, naming the option
])
@pytest.mark.slow  # the validated fixture: an atlas and chain runs, 1-2 min
def test_bad_input_exits_2_naming_the_field_and_writes_nothing(validated, capsys, argv, field):
    before = snapshot(validated)
    rc = main(["validate", str(validated), "--size", "6", "--seed", "3", "--T", str(T_RUN), *argv])
    err = capsys.readouterr().err.strip()
    assert rc == 2
    assert len(err.splitlines()) == 1 and field in err
    assert snapshot(validated) == before


def test_a_store_that_is_no_atlas_is_bad_input(tmp_path, capsys):
    assert main(["validate", str(tmp_path / "nothing.zarr")]) == 2
    assert "`store`" in capsys.readouterr().err
    assert not (tmp_path / "nothing.zarr").exists()
