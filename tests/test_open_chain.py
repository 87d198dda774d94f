"""The open chain (2N sites): its left-edge soliton on both solver paths, the hybridization of its two edge
modes, its empty right edge's own linear mode, its mirror symmetry, and the onset point on every path.

Independent references: the closed-form splitting delta against the eigenvalues of K; the paper-boundary
state (the far end is (c1/c2)^N away); Newton on the open chain from the padded paper state (no continuation);
the two-mode (dimer) model of the hybridized pair; lambda = -Gamma +- sqrt(h^2 - omega^2) of an empty edge.
"""

import json
import subprocess
import sys

import numpy as np
import pytest
from numpy.testing import assert_allclose

from workers import closed_forms as cf
from workers import status as st
from workers.lattice import (
    general_residual,
    make_lattice,
    phase_locked_jacobian_banded,
    phase_locked_residual,
)
from workers.newton import banded_solver, newton
from workers.open_chain import HYBRIDIZATION_FACTOR, pad_paper_state
from workers.stability import general_spectrum, phase_locked_spectrum
from workers.states import ONSET_NU, OPEN_ENTRY_FACTOR, mode_region, open_edges_separated, solve_line, solve_point

METHODS = ("phase-locked", "general")
RTOL_POWER = 1e-9  # the two solver paths, as on the paper boundary (tests/test_paths_agree.py)
ATOL_RE = 1e-8


def _newton_open(lat, nu, x0):
    """Newton on the open chain's phase-locked problem at fixed nu, from x0 (no continuation)."""
    return newton(lambda y: phase_locked_residual(y, lat, nu), lambda y: phase_locked_jacobian_banded(y, lat, nu),
                  banded_solver(1, 1), x0)


def _assert_same_spectrum(lam, ref, atol):
    """Two eigenvalue lists are the same multiset to ``atol`` (a greedy match: the lists are small)."""
    assert lam.size == ref.size
    left = list(ref)
    for x in lam:
        k = int(np.argmin(np.abs(np.asarray(left) - x)))
        assert abs(left[k] - x) < atol, (x, left[k])
        left.pop(k)


def _paper_phi(nu, c1, cells):
    """The paper-boundary real edge state at nu by Newton from the onset profile (nu small)."""
    lat = make_lattice(cells, c1, 1.0, "paper")
    r = _newton_open(lat, nu, cf.onset_profile(nu, lat.sites, c1, 1.0))
    assert r.converged
    return r.x


# --------------------------------------------------------------------------- the splitting of the edge pair
@pytest.mark.parametrize("c1,cells", [(0.3, 5), (0.5, 10), (0.6, 10), (0.8, 20), (0.9, 20), (0.9, 50), (0.95, 30)])
def test_edge_splitting_closed_form_is_the_smallest_eigenvalue_of_k(c1, cells):
    lat = make_lattice(cells, c1, 1.0, "open")
    e = np.linalg.eigvalsh(lat.k_dense())
    pair = np.sort(np.abs(e))[:2]
    delta = cf.open_edge_splitting(c1, 1.0, cells)
    assert_allclose(pair, [delta, delta], rtol=1e-9)  # +-delta: K is bipartite
    # the leading order (c2^2 - c1^2)/c2 (c1/c2)^N, good where (c1/c2)^(2N) is small
    if c1**(2 * cells) < 1e-6:
        assert_allclose(delta, (1 - c1 * c1) * c1**cells, rtol=1e-3)


@pytest.mark.parametrize("c1,c2,cells", [(0.9, 2.0, 8), (1.5, 2.5, 12)])
def test_edge_splitting_scales_with_c2(c1, c2, cells):
    """delta(c1, c2, N) = c2 delta(c1/c2, 1, N), and it is the eigenvalue of K at c2 != 1 too."""
    delta = cf.open_edge_splitting(c1, c2, cells)
    assert_allclose(delta, c2 * cf.open_edge_splitting(c1 / c2, 1.0, cells), rtol=1e-10)
    e = np.linalg.eigvalsh(make_lattice(cells, c1, c2, "open").k_dense())
    assert_allclose(np.min(np.abs(e)), delta, rtol=1e-9)


def test_edge_splitting_below_round_off_is_still_resolved():
    """At c1 = 0.5, N = 50 delta ~ 7e-16 is below the round-off of an eigensolver; the closed form still has it."""
    delta = cf.open_edge_splitting(0.5, 1.0, 50)
    assert_allclose(delta, 0.75 * 0.5**50, rtol=1e-12)


# --------------------------------------------------------------------------- mirror symmetry
def test_open_chain_is_mirror_symmetric_and_the_paper_chain_is_not():
    for cells in (7, 8):
        j = np.eye(2 * cells)[::-1]
        k = make_lattice(cells, 0.6, 1.0, "open").k_dense()
        assert np.array_equal(j @ k @ j, k)
        jp = np.eye(2 * cells - 1)[::-1]
        kp = make_lattice(cells, 0.6, 1.0, "paper").k_dense()
        assert not np.array_equal(jp @ kp @ jp, kp)


@pytest.mark.parametrize("omega,h,gamma,branch", [(0.1, 0.05, 0.04, -1), (0.2, 0.05, 0.04, 1), (0.15, 0.0, 0.0, 1)])
def test_mirrored_left_edge_state_is_a_right_edge_state_with_the_same_spectrum(omega, h, gamma, branch):
    cells, c1 = 12, 0.5
    a = solve_point(omega, c1, h, gamma, branch, cells=cells, boundary="open")
    b = solve_point(omega, c1, h, gamma, branch, cells=cells, boundary="open", method="general")
    assert a.status == st.OK and b.status == st.OK
    lat = a.lattice
    for s in (a, b):
        m = s.psi[::-1]
        x = np.ravel(np.column_stack([m.real, m.imag]))
        assert np.max(np.abs(general_residual(x, lat, omega, gamma, h))) < 1e-12
        w = np.abs(m) ** 2
        assert w[-lat.quarter:].sum() / w.sum() == pytest.approx(s.localization, abs=1e-14)
        spec_m = general_spectrum(x, lat, omega, gamma, h)
        _assert_same_spectrum(spec_m.eigenvalues, s.spectrum.eigenvalues, 1e-9)
        # the leading mode swaps ends under the mirror
        assert spec_m.mode_localization == pytest.approx(s.mode_localization_right, abs=1e-6)
    phi = (a.psi / (cf.zeta(h, gamma, branch) if h or gamma else 1.0)).real[::-1]
    nu = a.nu
    spec_pl = phase_locked_spectrum(phi, lat, nu, cf.chi(h, gamma), gamma, branch)
    _assert_same_spectrum(spec_pl.eigenvalues, a.spectrum.eigenvalues, 1e-9)


# --------------------------------------------------------------------------- the empty right edge (issue 18.4)
@pytest.mark.parametrize("method", METHODS)
def test_right_edge_linear_mode_of_the_open_chain(method):
    """s = -1, (Gamma, h) = (0.04, -0.05), c1 = 0.5, omega = -0.01, N = 30: the leading eigenvalue is the
    parametrically unstable linear mode of the empty right edge, -Gamma + sqrt(h^2 - omega^2), and its mode sits
    on the right edge (not in the bulk)."""
    omega, c1, h, gamma, branch, cells = -0.01, 0.5, -0.05, 0.04, -1, 30
    s = solve_point(omega, c1, h, gamma, branch, cells=cells, boundary="open", method=method)
    assert s.status == st.OK
    assert s.localization > 0.9999  # the soliton itself sits on the left edge
    pair = cf.edge_eigenvalues_zero(omega, h, gamma)  # [-Gamma + sqrt(h^2 - w^2), -Gamma - sqrt(...)]
    assert abs(pair[0] - 0.00899) < 1e-5  # |omega| < chi: unstable (the value docs/open_chain.md quotes)
    lam = s.spectrum.eigenvalues
    for p in pair:
        assert np.min(np.abs(lam - p)) < 1e-9
    assert abs(s.spectrum.leading - pair[0]) < 1e-9
    assert s.spectrum.mode_localization < 1e-6
    assert s.mode_localization_right > 0.999
    assert mode_region(s.spectrum.mode_localization, s.mode_localization_right) == "right_edge"
    # the paper boundary has no right edge mode: the pair is absent and the state is stable there
    p = solve_point(omega, c1, h, gamma, branch, cells=cells, boundary="paper", method=method)
    assert np.min(np.abs(p.spectrum.eigenvalues - pair[0])) > 1e-3
    assert p.spectrum.max_re_lambda < 0


def test_right_edge_instability_window_is_abs_omega_below_chi():
    """Along s = -1 on the open chain, max Re lambda >= -Gamma + sqrt(h^2 - omega^2) > 0 for |omega| < chi, with
    equality where the soliton itself is stable (then the rate is the right edge's, its mode on the right). Past
    chi the right-edge pair is stable, -Gamma < Re lambda < 0, and it still leads where the soliton's own
    eigenvalues sit at -Gamma."""
    h, gamma, c1 = 0.05, 0.04, 0.3
    chi = cf.chi(h, gamma)
    omega = np.linspace(-0.025, 0.045, 15)
    line = solve_line(omega, c1, h, gamma, -1, cells=16, boundary="open")
    a = line.arrays
    assert (a["status"] == st.OK).all()
    inside = np.abs(omega) < chi
    rate = np.array([cf.edge_eigenvalues_zero(w, h, gamma)[0].real for w in omega])
    assert inside.sum() >= 10 and (rate[inside] > 0).all() and (rate[~inside] < 0).all()
    assert_allclose(a["max_re_lambda"][inside], rate[inside], atol=1e-9)
    assert (a["mode_localization_right"][inside] > 0.99).all()
    paper = solve_line(omega, c1, h, gamma, -1, cells=16, boundary="paper")
    assert (paper.arrays["max_re_lambda"] < 0).all()  # c1 = 0.3: the soliton is stable on the paper boundary
    assert_allclose(a["max_re_lambda"], np.maximum(rate, paper.arrays["max_re_lambda"]), atol=1e-9)


# --------------------------------------------------------------------------- the left-edge state on both paths
@pytest.mark.slow  # two 50-cell lines on both paths: ~20 s
def test_open_chain_left_edge_state_equals_the_paper_boundary_state():
    """c1 = 0.5, 50 cells: the far end is 0.5^50 away, so inside the gap the open chain's left-edge state is the
    paper-boundary state to 1e-8 in power, on both paths, along the issue's line (which starts below the onset);
    and the two paths agree on the open chain as they do on the paper boundary."""
    c1, h, gamma, branch = 0.5, 0.05, 0.04, -1
    omega = np.linspace(-0.1, 0.6, 29)
    nu = np.asarray(cf.nu_of_omega(omega, h, gamma, branch))
    lines = {}
    for method in METHODS:
        op = solve_line(omega, c1, h, gamma, branch, boundary="open", method=method, with_mode=False).arrays
        pa = solve_line(omega, c1, h, gamma, branch, boundary="paper", method=method, with_mode=False).arrays
        assert_allclose(op["status"], pa["status"])
        assert (op["status"][nu > 1e-9] == st.OK).all()
        gap = (nu > 1e-9) & (nu < 0.45)  # band edge at c2 - c1 = 0.5
        assert gap.sum() >= 15
        assert_allclose(op["power"][gap], pa["power"][gap], rtol=1e-8)
        assert (op["localization"][gap] > 0.99).all()
        # in the band the state reaches the far end and the two boundaries do differ (the comparison can fail)
        band = nu > 0.52
        assert band.sum() >= 3 and (np.abs(op["power"][band] / pa["power"][band] - 1) > 1e-3).all()
        # the same states, yet different bulk bands (2N vs 2N - 1 sites): max Re lambda differs somewhere in the gap
        # (the right edge's own mode aside, |omega| < chi)
        gap_out = gap & (np.abs(omega) > cf.chi(h, gamma))
        assert np.max(np.abs(op["max_re_lambda"][gap_out] - pa["max_re_lambda"][gap_out])) > 1e-5
        lines[method] = op
    _assert_paths_agree(lines["phase-locked"], lines["general"])


def _assert_paths_agree(a, b):
    assert_allclose(a["status"], b["status"])
    ok = a["status"] == st.OK
    assert_allclose(b["power"][ok], a["power"][ok], rtol=RTOL_POWER)
    assert np.max(np.abs(b["max_re_lambda"][ok] - a["max_re_lambda"][ok])) < ATOL_RE
    assert_allclose(b["localization"][ok], a["localization"][ok], atol=1e-9)


def test_c1_09_line_exists_on_both_paths_and_a_grid_shift_follows_the_same_state():
    """c1 = 0.9, 50 cells (delta ~ 1e-3): from the onset into the band, no point is not_converged, the two paths
    agree, and two grids 0.001 apart follow one smooth left-edge branch (the union of the two lines is monotone in
    power and each point lies on the other grid's interpolant)."""
    c1, h, gamma, branch = 0.9, 0.05, 0.04, -1
    lines = {}
    for shift in (0.0, 0.001):
        omega = np.linspace(-0.05, 0.3, 15) + shift
        for method in METHODS:
            a = solve_line(omega, c1, h, gamma, branch, boundary="open", method=method, with_mode=False).arrays
            assert not (a["status"] == st.NOT_CONVERGED).any()
            nu = np.asarray(cf.nu_of_omega(omega, h, gamma, branch))
            assert (a["status"][nu > 0.01] == st.OK).all()
            lines[shift, method] = (omega, a)
        _assert_paths_agree(lines[shift, "phase-locked"][1], lines[shift, "general"][1])
    (w0, a0), (w1, a1) = lines[0.0, "phase-locked"], lines[0.001, "phase-locked"]
    ok0, ok1 = a0["status"] == st.OK, a1["status"] == st.OK
    w0, p0, l0 = w0[ok0], a0["power"][ok0], a0["localization"][ok0]
    w1, p1, l1 = w1[ok1], a1["power"][ok1], a1["localization"][ok1]
    w = np.concatenate([w0, w1])
    p = np.concatenate([p0, p1])[np.argsort(w)]
    assert (np.diff(p) > 0).all()
    inner = (w1 > w0[0]) & (w1 < w0[-1])
    assert inner.sum() >= 10
    assert_allclose(p1[inner], np.interp(w1[inner], w0, p0), rtol=0.03)
    assert_allclose(l1[inner], np.interp(w1[inner], w0, l0), atol=0.03)


@pytest.mark.parametrize("method", METHODS)
def test_c1_09_state_exists_and_is_the_left_edge_state(method):
    """The issue's point: omega = 0.15, c1 = 0.9, (h, Gamma) = (0.05, 0.04), s = 1, 50 cells, open chain.
    Reference: Newton on the open chain from the padded paper-boundary state at nu = 0.12 (no continuation)."""
    omega, c1, h, gamma, branch = 0.15, 0.9, 0.05, 0.04, 1
    s = solve_point(omega, c1, h, gamma, branch, boundary="open", method=method)
    assert s.status == st.OK, s.message
    paper = solve_point(omega, c1, h, gamma, branch, boundary="paper")
    lat = s.lattice
    phi_paper = (paper.psi / cf.zeta(h, gamma, branch)).real
    ref = _newton_open(lat, s.nu, pad_paper_state(phi_paper, 1))
    assert ref.converged
    assert_allclose(s.power, float(np.sum(ref.x**2)), rtol=RTOL_POWER)
    assert_allclose(np.abs(s.psi), np.abs(ref.x), atol=1e-9)
    spec = phase_locked_spectrum(ref.x, lat, s.nu, cf.chi(h, gamma), gamma, branch)
    assert abs(s.spectrum.max_re_lambda - spec.max_re_lambda) < ATOL_RE
    assert s.power == pytest.approx(2.54, abs=0.01) and s.spectrum.max_re_lambda == pytest.approx(0.069, abs=1e-3)
    # nu = 0.12 is past the band edge c2 - c1 = 0.1: the state spreads, but its weight is on the left half
    w = np.abs(s.psi) ** 2
    assert w[: lat.sites // 2].sum() / w.sum() > 0.8


# --------------------------------------------------------------------------- hybridization of the edge pair
def test_hybridized_status_exactly_where_nu_is_of_the_order_of_the_splitting():
    c1, cells = 0.9, 50
    delta = cf.open_edge_splitting(c1, 1.0, cells)
    assert 5e-4 < delta < 2e-3
    f = np.array([0.5, 2.0, 5.0, 9.9, 10.1, 20.0, 50.0])
    nu = f * delta
    for method in METHODS:
        a = solve_line(nu, c1, 0.0, 0.0, 1, cells=cells, boundary="open", method=method, with_mode=False).arrays
        want = np.where(f <= HYBRIDIZATION_FACTOR, st.EDGE_MODES_HYBRIDIZED, st.OK)
        assert list(a["status"]) == list(want)
        assert np.isnan(a["power"][f <= HYBRIDIZATION_FACTOR]).all()
    # the paper boundary has a single edge: the same points are ordinary edge states
    p = solve_line(nu, c1, 0.0, 0.0, 1, cells=cells, boundary="paper", with_mode=False).arrays
    assert (p["status"] == st.OK).all()
    s = solve_point(float(nu[1]), c1, 0.0, 0.0, 1, cells=cells, boundary="open")
    assert s.status == st.EDGE_MODES_HYBRIDIZED and "hybridize" in s.message


@pytest.mark.parametrize("cells,c1", [(10, 0.6), (10, 0.8), (20, 0.8), (20, 0.9), (50, 0.95)])
def test_no_open_line_is_not_converged_where_the_edges_separate(cells, c1):
    """The issue's failing range (c1 >= 0.9 at 50 cells, >= 0.8 at 20, >= 0.6 at 10): every point above
    10 delta has the left-edge state, on both branches."""
    assert open_edges_separated(c1, 1.0, cells)
    omega = np.linspace(-0.1, 0.6, 29)
    delta = cf.open_edge_splitting(c1, 1.0, cells)
    for branch in (1, -1):
        a = solve_line(omega, c1, 0.05, 0.04, branch, cells=cells, boundary="open", with_mode=False).arrays
        nu = np.asarray(cf.nu_of_omega(omega, 0.05, 0.04, branch))
        assert list(a["status"][nu > HYBRIDIZATION_FACTOR * delta]) == [st.OK] * int((nu > 10 * delta).sum())
        ok = a["status"] == st.OK
        assert ok.sum() >= 5
        # the first state is the left-edge one: as localized as the paper-boundary state (a two-edge state has
        # about half of that in the first quarter, a right-edge state none)
        k = np.flatnonzero(ok)[0]
        p = solve_line(omega[k:k + 1], c1, 0.05, 0.04, branch, cells=cells, with_mode=False).arrays
        assert a["localization"][k] > 0.8 * p["localization"][0]


@pytest.mark.parametrize("cells,c1", [(10, 0.9), (20, 0.95), (50, 0.97)])
def test_too_short_open_chain_is_hybridized_on_the_whole_line(cells, c1):
    """4 delta >= c2 - c1: the left-edge state would separate only inside the band, where no state is an edge
    state; the whole line says so rather than reporting a two-edge state (or not_converged)."""
    delta = cf.open_edge_splitting(c1, 1.0, cells)
    assert OPEN_ENTRY_FACTOR * delta >= 1.0 - c1 and not open_edges_separated(c1, 1.0, cells)
    omega = np.linspace(-0.1, 0.6, 15)
    a = solve_line(omega, c1, 0.05, 0.04, -1, cells=cells, boundary="open", with_mode=False).arrays
    nu = np.asarray(cf.nu_of_omega(omega, 0.05, 0.04, -1))
    assert (a["status"][nu > ONSET_NU] == st.EDGE_MODES_HYBRIDIZED).all()
    s = solve_point(0.5, c1, 0.05, 0.04, -1, cells=cells, boundary="open")
    assert s.status == st.EDGE_MODES_HYBRIDIZED and "every nu" in s.message
    # the paper boundary (one edge) has its states there
    p = solve_line(omega, c1, 0.05, 0.04, -1, cells=cells, with_mode=False).arrays
    assert (p["status"][nu > ONSET_NU] == st.OK).sum() >= 10


@pytest.mark.parametrize("c1,cells", [(0.5, 10), (0.7, 20)])
def test_the_hybridization_physics_behind_the_status(c1, cells):
    """The left-edge state of the open chain carries the two-mode share (1 - sqrt(1 - 4 delta^2/nu^2))/2 of its
    power on the right half (it exists only above 2 delta), independent Newton from the padded paper state."""
    delta = cf.open_edge_splitting(c1, 1.0, cells)
    lat = make_lattice(cells, c1, 1.0, "open")
    for f in (2.5, 3.0, 4.0):
        nu = f * delta
        r = _newton_open(lat, nu, pad_paper_state(_paper_phi(nu, c1, cells), 1))
        assert r.converged
        w = r.x**2
        assert_allclose(w[lat.sites // 2:].sum() / w.sum(), cf.open_edge_right_share(nu, delta), rtol=0.03)
    assert_allclose(cf.open_edge_right_share(HYBRIDIZATION_FACTOR * delta, delta), 0.0101, atol=1e-4)
    # below 2 delta no left-edge state: Newton from the left-localized guess ends on a two-edge state (or fails)
    nu = 1.5 * delta
    r = _newton_open(lat, nu, pad_paper_state(_paper_phi(nu, c1, cells), 1))
    if r.converged:
        w = r.x**2
        assert w[lat.sites // 2:].sum() / w.sum() > 0.45


# --------------------------------------------------------------------------- the onset point
@pytest.mark.parametrize("boundary", ["paper", "open"])
@pytest.mark.parametrize("method", METHODS)
def test_onset_point_is_below_onset_on_both_branches(boundary, method):
    """omega = s chi exactly, a few ulp above it, and the grid point that round-off puts at nu ~ 1e-17: only the
    trivial state exists there, so never ``ok``; a little above the onset the state is there with P ~ slope nu."""
    h, gamma, c1 = 0.05, 0.04, 0.5
    chi = cf.chi(h, gamma)
    grid = np.linspace(-0.1, 0.6, 141)
    for branch in (1, -1):
        onset = branch * chi
        near = grid[np.argmin(np.abs(grid - onset))]
        omega = np.array([onset, np.nextafter(onset, 1.0), onset + 4 * abs(np.spacing(onset)), near, onset + 1e-3])
        nu = np.asarray(cf.nu_of_omega(omega, h, gamma, branch))
        assert (np.abs(nu[:4]) < ONSET_NU).all() and (nu[1:3] > 0).all()
        a = solve_line(omega, c1, h, gamma, branch, cells=20, boundary=boundary, method=method).arrays
        assert list(a["status"][:4]) == [st.BELOW_ONSET] * 4
        assert np.isnan(a["power"][:4]).all() and np.isnan(a["max_re_lambda"][:4]).all()
        assert a["status"][4] == st.OK
        assert_allclose(a["power"][4] / 1e-3, cf.onset_slope(c1, 1.0), rtol=1e-2)
    # the default grid of the issue: s = -1 has a grid point at nu ~ +1e-17 (s = +1 gets nu <= 0 by round-off)
    nu_grid = grid + chi
    assert ((nu_grid > 0) & (nu_grid < 1e-15)).any()


def test_no_ok_point_has_near_zero_power():
    c1, h, gamma = 0.6, 0.05, 0.04
    omega = np.linspace(-0.1, 0.6, 141)
    for branch in (1, -1):
        a = solve_line(omega, c1, h, gamma, branch, cells=20, boundary="open", with_mode=False).arrays
        ok = a["status"] == st.OK
        nu = np.asarray(cf.nu_of_omega(omega, h, gamma, branch))
        assert ok.sum() > 50
        assert (a["power"][ok] > 0.5 * cf.onset_slope(c1, 1.0) * np.minimum(nu[ok], 0.05)).all()
        float_vars = [k for k, v in a.items() if v.dtype.kind == "f"]
        for k in float_vars:  # the store's contract: NaN where status != ok
            assert np.isnan(a[k][~ok]).all(), k


# --------------------------------------------------------------------------- sweep point
def _point(*args):
    return subprocess.run([sys.executable, "-m", "sweep.cli", "point", *args, "--json"], capture_output=True,
                          text=True, timeout=300)


def test_sweep_point_on_the_open_chain():
    r = _point("--omega", "0.15", "--c1", "0.9", "--h", "0.05", "--gamma", "0.04", "--boundary", "open")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    ref = solve_point(0.15, 0.9, 0.05, 0.04, 1, boundary="open", method="general")
    assert out["status"] == "ok" and out["boundary"] == "open" and out["sites"] == 100
    assert_allclose(out["power"], ref.power, rtol=RTOL_POWER)
    assert abs(out["max_re_lambda"] - ref.spectrum.max_re_lambda) < ATOL_RE
    assert out["leading_mode"] == "left_edge"
    assert_allclose(out["edge_splitting"], cf.open_edge_splitting(0.9, 1.0, 50), rtol=1e-12)
    r = _point("--omega", "0.005", "--c1", "0.9", "--boundary", "open")
    assert r.returncode == 1
    out = json.loads(r.stdout)
    assert out["status"] == "edge_modes_hybridized" and out["power"] is None and "hybridize" in out["message"]
