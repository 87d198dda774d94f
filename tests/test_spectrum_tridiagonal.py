"""The tridiagonal spectrum path (workers.spectrum_tridiagonal) against LAPACK's dense eigenvalues.

Independent computations: ``numpy.linalg.eigvals`` of the dense B A (max Re lambda to 1e-9, the leading
eigenvalue's type) on random indefinite pairs and on lines of both branches, conservative and driven, across
the stability boundaries and up to the band edge, 20 to 400 cells; the certificate against a matrix the
reduction did not see; the exact phase mode of the conservative case.
"""

from __future__ import annotations

import numpy as np
import pytest

from workers import spectrum_structured as ss
from workers import spectrum_tridiagonal as tri
from workers import status as st
from workers.states import solve_line


def _max_re(sigma, gamma):
    lam = -gamma + np.sqrt(gamma * gamma - np.asarray(sigma, dtype=complex))
    j = int(np.argmax(lam.real))
    return float(lam.real[j]), abs(lam.imag[j]) > 1e-7


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("gamma", [0.0, 0.04, 0.5])
def test_random_indefinite_pairs_agree_with_dense(seed, gamma):
    rng = np.random.default_rng(seed)
    m = int(rng.integers(5, 120))
    a, b, kap = rng.normal(size=m), rng.normal(size=m), rng.uniform(0.3, 1.0, m - 1)
    bands = ss.ba_bands(a, b, kap)
    ref = np.linalg.eigvals(ss.bands_to_dense(bands))
    assert np.any(ref.imag != 0)  # complex pairs: the case that needs the hyperbolic rotations
    sigma, info = tri.certified_sigma(a, b, kap, bands, gamma)
    if sigma is None:  # allowed (the caller computes densely), but not for these small, benign cases
        pytest.fail(f"not certified: {info}")
    assert sigma.size == m
    mr, cplx = _max_re(sigma, gamma)
    mr_ref, cplx_ref = _max_re(ref, gamma)
    assert abs(mr - mr_ref) <= 1e-9
    assert cplx == cplx_ref
    # every eigenvalue, not only the leading one, is found (coarsely: the far ones are not polished)
    key = lambda v: np.lexsort((np.round(v.imag, 4), np.round(v.real, 4)))  # noqa: E731
    assert np.allclose(np.sort_complex(sigma), np.sort_complex(ref), atol=1e-5) or \
        np.allclose(sigma[key(sigma)], ref[key(ref)], atol=1e-5)


def test_the_certificate_is_against_b_a_itself():
    """Approximations from one pair, certified against the band of another: never a wrong answer."""
    rng = np.random.default_rng(7)
    m = 40
    a, b, kap = rng.normal(size=m), rng.normal(size=m), rng.uniform(0.3, 1.0, m - 1)
    other = ss.ba_bands(a + 0.05 * rng.normal(size=m), b, kap)
    ref = np.linalg.eigvals(ss.bands_to_dense(other))
    for gamma in (0.0, 0.1):
        sigma, _ = tri.certified_sigma(a, b, kap, other, gamma)
        if sigma is not None:  # polished to the true eigenvalues of `other`, or refused
            assert abs(_max_re(sigma, gamma)[0] - _max_re(ref, gamma)[0]) <= 1e-9


LINES = [  # (c1, h, gamma, branch, cells, omega): conservative and driven, both branches, boundaries, band edge
    (0.6, 0.0, 0.0, 1, 20, np.linspace(0.01, 0.39, 20)),      # up to the band edge nu -> c2 - c1 = 0.4
    (0.45, 0.0, 0.0, 1, 70, np.linspace(0.02, 0.2, 9)),      # finite-size oscillatory instabilities
    (0.6, 0.05, 0.04, -1, 50, np.linspace(0.33, 0.35, 12)),   # across the s = -1 boundary omega ~ 0.3394
    (0.6, 0.05, 0.04, 1, 70, np.linspace(0.05, 0.42, 9)),
    (0.85, -0.05, 0.04, -1, 60, np.linspace(0.0, 0.15, 12)),  # narrow gap, near the band edge
]


@pytest.mark.parametrize("line", LINES, ids=[f"c1={x[0]},h={x[1]},s={x[3]},N={x[4]}" for x in LINES])
def test_tridiagonal_equals_dense_on_lines(line):
    c1, h, gamma, branch, cells, omega = line
    dense = solve_line(omega, c1, h, gamma, branch, cells=cells, with_mode=False).arrays
    before = dict(tri.STATS)
    fast = solve_line(omega, c1, h, gamma, branch, cells=cells, with_mode=False, spectrum="tridiagonal").arrays
    ok = dense["status"] == st.OK
    assert ok.sum() >= 7
    np.testing.assert_array_equal(fast["status"], dense["status"])
    np.testing.assert_allclose(fast["max_re_lambda"][ok], dense["max_re_lambda"][ok], rtol=0, atol=1e-9)
    assert np.array_equal(fast["leading_imag"][ok] > 1e-7, dense["leading_imag"][ok] > 1e-7)
    points = tri.STATS["points"] - before["points"]
    fallbacks = tri.STATS["fallback"] - before["fallback"]
    assert points >= ok.sum() and fallbacks <= 0.2 * points


def test_phase_mode_is_exactly_zero():
    """Conservative: A phi = 0, sigma = 0 exactly; max Re lambda is 0 (not sqrt(round-off)) where stable."""
    omega = np.linspace(0.01, 0.3, 15)
    a = solve_line(omega, 0.3, 0.0, 0.0, 1, cells=30, spectrum="tridiagonal", with_mode=False).arrays
    b = solve_line(omega, 0.3, 0.0, 0.0, 1, cells=30, with_mode=False).arrays
    ok = b["status"] == st.OK
    np.testing.assert_allclose(a["max_re_lambda"][ok], b["max_re_lambda"][ok], atol=1e-9)
    assert np.all(a["max_re_lambda"][ok] >= 0)


@pytest.mark.slow
def test_tridiagonal_equals_dense_at_400_cells():
    """The largest lattice of the issue, both branches, near the s = -1 boundary and in the s = +1 instability."""
    for branch, omega in ((-1, np.array([0.30, 0.339, 0.34])), (1, np.array([0.1, 0.3]))):
        dense = solve_line(omega, 0.6, 0.05, 0.04, branch, cells=400, with_mode=False).arrays
        fast = solve_line(omega, 0.6, 0.05, 0.04, branch, cells=400, with_mode=False, spectrum="tridiagonal").arrays
        ok = dense["status"] == st.OK
        assert ok.sum() >= 2
        np.testing.assert_allclose(fast["max_re_lambda"][ok], dense["max_re_lambda"][ok], rtol=0, atol=1e-9)
        assert np.array_equal(fast["leading_imag"][ok] > 1e-7, dense["leading_imag"][ok] > 1e-7)


def _point(c1, h, gamma, branch, cells, omega):
    """(a_diag, b_diag, kappa, bands) of the phase-locked state at one omega (workers.stability's matrices)."""
    from workers import closed_forms as cf

    line = solve_line([omega], c1, h, gamma, branch, cells=cells, keep_states=True, with_mode=False)
    s = line.states[0]
    assert s.psi is not None
    chi = cf.chi(h, gamma)
    phi = (np.conj(cf.zeta(h, gamma, branch)) * s.psi).real
    a = phi**2 - (s.nu + 2 * branch * chi)
    b = 3 * phi**2 - s.nu
    return a, b, s.lattice.kappa, ss.ba_bands(a, b, s.lattice.kappa)


NEAR_ONSET = [(0.6, -0.05, 0.04, -1, 200, -0.025), (0.6, -0.05, 0.04, -1, 200, 0.018),
              (0.6, 0.05, 0.04, 1, 200, 0.04), (0.6, 0.05, 0.04, 1, 200, 0.08)]


@pytest.mark.slow
def test_another_factorization_is_tried_before_the_dense_fallback(monkeypatch):
    """Near the onset at 200 cells the least-growth factorization's reduction is sometimes not certified; the
    next of the four candidates (A or B, either end) then is, and agrees with LAPACK. With one candidate only,
    fewer points are certified."""
    certified = {1: 0, tri.MAX_CANDIDATES: 0}
    retried = 0
    for point in NEAR_ONSET:
        a, b, kap, bands = _point(*point)
        gamma = point[2]
        ref = np.linalg.eigvals(ss.bands_to_dense(bands))
        mr_ref, cplx_ref = _max_re(ref, gamma)
        for n in certified:
            monkeypatch.setattr(tri, "MAX_CANDIDATES", n)
            sigma, info = tri.certified_sigma(a, b, kap, bands, gamma)
            if sigma is not None:
                certified[n] += 1
                retried += n > 1 and info["candidates"] > 1
                mr, cplx = _max_re(sigma, gamma)
                assert abs(mr - mr_ref) <= 1e-9 and cplx == cplx_ref
    assert retried >= 1
    assert certified[tri.MAX_CANDIDATES] > certified[1]


@pytest.mark.slow
def test_narrow_gap_line_at_200_cells_equals_dense():
    """c1 = 0.95 (gap 0.05), 200 cells, both branches, strongly unstable: the reductions lose the spectrum here
    (eigenvalues off by about 0.05), so those points must be refused and computed densely; max Re lambda equals
    LAPACK's to 1e-9 with the same leading type either way."""
    omega = np.array([-0.05, 0.2, 0.45])
    for branch in (1, -1):
        dense = solve_line(omega, 0.95, 0.05, 0.04, branch, cells=200, with_mode=False).arrays
        before = dict(tri.STATS)
        fast = solve_line(omega, 0.95, 0.05, 0.04, branch, cells=200, with_mode=False, spectrum="tridiagonal").arrays
        ok = dense["status"] == st.OK
        assert ok.sum() >= 2
        np.testing.assert_array_equal(fast["status"], dense["status"])
        np.testing.assert_allclose(fast["max_re_lambda"][ok], dense["max_re_lambda"][ok], rtol=0, atol=1e-9)
        assert np.array_equal(fast["leading_imag"][ok] > 1e-7, dense["leading_imag"][ok] > 1e-7)
        assert tri.STATS["points"] - before["points"] >= ok.sum()
    # a refused point
    a, b, kap, bands = _point(0.95, 0.05, 0.04, 1, 200, 0.45)
    sigma, info = tri.certified_sigma(a, b, kap, bands, 0.04)
    if sigma is None:
        assert info["reason"] in ("hopeless", "radius", "pairing")
        if info["reason"] != "hopeless":  # a hopeless reduction ends the search; otherwise every one was tried
            assert info["candidates"] == tri.MAX_CANDIDATES
    else:
        ref = np.linalg.eigvals(ss.bands_to_dense(bands))
        assert abs(_max_re(sigma, 0.04)[0] - _max_re(ref, 0.04)[0]) <= 1e-9


def test_hopeless_streak_pattern():
    """After HOPELESS_STREAK hopeless points in a row, only every HOPELESS_RETRY-th point of the run is attempted;
    any other outcome ends the run."""
    s = tri.HopelessStreak()
    pattern = []
    for _ in range(2 + 3 * tri.HOPELESS_RETRY):
        go = s.attempt()
        pattern.append(go)
        s.record({"reason": "hopeless"} if go else None)
    n0, r = tri.HOPELESS_STREAK, tri.HOPELESS_RETRY
    expected = [k < n0 or (k - n0) % r == r - 1 for k in range(len(pattern))]
    assert pattern == expected and pattern.count(False) > pattern.count(True)
    s.record({"rounds": 1})  # a certified point
    assert s.streak == 0 and s.attempt()


def test_skipped_points_are_the_dense_ones(monkeypatch):
    """A line whose every point is hopeless: the skipped points are computed by the dense path, so the line equals
    the dense line exactly, and the attempts are the ones of the streak pattern."""
    omega = np.linspace(0.05, 0.4, 12)
    dense = solve_line(omega, 0.6, 0.05, 0.04, -1, cells=20, with_mode=False).arrays
    calls = []

    def hopeless(*args, **kw):
        calls.append(1)
        return None, {"reason": "hopeless", "candidates": 1}

    monkeypatch.setattr(tri, "certified_sigma", hopeless)
    before = dict(tri.STATS)
    fast = solve_line(omega, 0.6, 0.05, 0.04, -1, cells=20, with_mode=False, spectrum="tridiagonal").arrays
    ok = dense["status"] == st.OK
    assert ok.sum() == omega.size
    np.testing.assert_array_equal(fast["max_re_lambda"], dense["max_re_lambda"])
    n0, r = tri.HOPELESS_STREAK, tri.HOPELESS_RETRY
    assert len(calls) == sum(k < n0 or (k - n0) % r == r - 1 for k in range(omega.size))
    assert tri.STATS["skipped"] - before["skipped"] == omega.size - len(calls)
    assert tri.STATS["fallback"] - before["fallback"] == omega.size


def _split(sigma):
    sigma = np.asarray(sigma, dtype=complex)
    real = np.abs(sigma.imag) <= 1e-8 * max(1.0, float(np.abs(sigma).max()))
    up = sigma[~real & (sigma.imag > 0)]
    return np.sort(sigma.real[real]), up[np.argsort(up.real)]


@pytest.mark.parametrize("seed", range(4))
def test_a_wrong_warm_start_is_never_accepted(seed):
    """Starting roots that are wrong (another matrix's spectrum, the true one with its leading eigenvalue moved into
    the stable half plane or dropped for two stable reals): warm_sigma certifies the true max Re lambda or
    refuses; a start with the wrong number of roots is refused at once."""
    rng = np.random.default_rng(seed)
    m = 60
    a, b, kap = rng.normal(size=m), rng.normal(size=m), rng.uniform(0.3, 1.0, m - 1)
    bands = ss.ba_bands(a, b, kap)
    ref = np.linalg.eigvals(ss.bands_to_dense(bands))
    gamma = 0.04
    mr_ref, cplx_ref = _max_re(ref, gamma)
    other = np.linalg.eigvals(ss.bands_to_dense(ss.ba_bands(a + 0.3 * rng.normal(size=m), b, kap)))
    re, cx = _split(ref)
    lam = -gamma + np.sqrt(gamma * gamma - ref.astype(complex))
    lead = ref[int(np.argmax(lam.real))]
    if lead.imag != 0:  # drop the leading pair for two far, stable real roots
        k = int(np.argmin(np.abs(cx - (lead if lead.imag > 0 else np.conj(lead)))))
        wrong_lead = (np.sort(np.concatenate([re, [5.0, 6.0]])), np.delete(cx, k))
    else:  # move the leading real root far into the stable side
        k = int(np.argmin(np.abs(re - lead.real)))
        wrong_lead = (np.sort(np.where(np.arange(re.size) == k, 7.0, re)), cx)
    starts = [_split(other), wrong_lead, (re + 0.05, cx + 0.05j)]
    for start in starts:
        sigma, info = tri.warm_sigma(bands, gamma, start)
        if sigma is not None:
            mr, cplx = _max_re(sigma, gamma)
            assert abs(mr - mr_ref) <= 1e-9 and cplx == cplx_ref
        else:
            assert info["reason"] in ("radius", "pairing", "count")
    sigma, info = tri.warm_sigma(bands, gamma, (re[1:], cx))
    assert sigma is None and info["reason"] == "count"


def test_warm_start_from_a_wrong_line_equals_dense(monkeypatch):
    """line_sigma with WARM_START and a line history taken from another line (wrong starts), every cold attempt
    hopeless: each point is certified from its warm start or computed densely, and equals LAPACK to 1e-9 with the
    same leading type; the counters split the points into warm-certified ones and fallbacks."""
    omega = np.linspace(0.05, 0.4, 10)
    states = solve_line(omega, 0.6, 0.05, 0.04, -1, cells=20, keep_states=True, with_mode=False).states
    wrong = solve_line(omega, 0.3, 0.05, 0.04, 1, cells=20, keep_states=True, with_mode=False).states
    from workers import closed_forms as cf

    def matrices(s, branch):
        phi = (np.conj(cf.zeta(0.05, 0.04, branch)) * s.psi).real
        chi = cf.chi(0.05, 0.04)
        a = phi**2 - (s.nu + 2 * branch * chi)
        b = 3 * phi**2 - s.nu
        return a, b, s.lattice.kappa, ss.ba_bands(a, b, s.lattice.kappa)

    monkeypatch.setattr(tri, "certified_sigma", lambda *a, **kw: (None, {"reason": "hopeless", "candidates": 1}))
    before = dict(tri.STATS)
    streak = tri.HopelessStreak()
    n = 0
    for s, w in zip(states, wrong):
        if s.psi is None or w.psi is None:
            continue
        a, b, kap, bands = matrices(s, -1)
        ref = np.linalg.eigvals(ss.bands_to_dense(bands))
        streak.history = streak.history[-1:] + [(w.nu,) + _split(np.linalg.eigvals(ss.bands_to_dense(
            matrices(w, 1)[3])))]  # the wrong line's spectra as the history
        if len(streak.history) < 2:
            continue
        sigma = tri.line_sigma(a, b, kap, bands, 0.04, exact_zero=False, streak=streak, nu=s.nu, warm=True,
                               dense=lambda bands=bands: np.linalg.eigvals(ss.bands_to_dense(bands)))
        mr, cplx = _max_re(sigma, 0.04)
        mr_ref, cplx_ref = _max_re(ref, 0.04)
        assert abs(mr - mr_ref) <= 1e-9 and cplx == cplx_ref
        n += 1
    assert n >= 6
    d = {k: tri.STATS[k] - before[k] for k in tri.STATS}
    assert d["warm"] + d["fallback"] == n  # (the stand-in for certified_sigma does not count its points)
    assert d["warm_refused"] + d["warm"] <= n


def test_the_warm_spectrum_warm_starts_the_hopeless_points_and_the_plain_one_does_not(monkeypatch):
    """``spectrum = "tridiagonal-warm"`` (a spec value): on a line whose every cold attempt is hopeless, the points
    after the first two are tried from the line's previous spectra and some certified so; the line equals LAPACK
    to 1e-9 with the same leading types. ``"tridiagonal"`` (with the module switch off) never tries one."""
    omega = np.linspace(0.05, 0.4, 36)
    dense = solve_line(omega, 0.3, 0.05, 0.04, -1, cells=20, with_mode=False).arrays
    ok = dense["status"] == st.OK
    assert ok.sum() == omega.size
    monkeypatch.setattr(tri, "certified_sigma", lambda *a, **kw: (None, {"reason": "hopeless", "candidates": 1}))
    monkeypatch.setattr(tri, "WARM_START", False)
    monkeypatch.setattr(tri, "WARM_FAIL_STREAK", 10**6)  # every point tries (19 of 34 tries certify here)
    for spectrum, warm in (("tridiagonal", False), ("tridiagonal-warm", True)):
        before = dict(tri.STATS)
        fast = solve_line(omega, 0.3, 0.05, 0.04, -1, cells=20, with_mode=False, spectrum=spectrum).arrays
        np.testing.assert_allclose(fast["max_re_lambda"], dense["max_re_lambda"], rtol=0, atol=1e-9)
        assert np.array_equal(fast["leading_imag"] > 1e-7, dense["leading_imag"] > 1e-7)
        d = {k: tri.STATS[k] - before[k] for k in tri.STATS}
        if warm:
            assert d["warm"] >= 8 and d["warm_refused"] >= 1 and d["warm"] + d["fallback"] == omega.size, d
        else:
            assert d["warm"] == d["warm_refused"] == 0 and d["fallback"] == omega.size, d


@pytest.mark.slow
def test_warm_start_certifies_narrow_gap_points_at_200_cells(monkeypatch):
    """c1 = 0.95, 200 cells, s = -1, nu from about 0.2 on: every reduction is hopeless there; with the warm start
    (``spectrum = "tridiagonal-warm"``) some
    points are certified from the previous points' spectra, and the whole line equals LAPACK to 1e-9 with the same
    leading type."""
    omega = np.linspace(0.18, 0.285, 7)
    dense = solve_line(omega, 0.95, 0.05, 0.04, -1, cells=200, with_mode=False).arrays
    monkeypatch.setattr(tri, "WARM_FAIL_STREAK", 10**6)
    before = dict(tri.STATS)
    fast = solve_line(omega, 0.95, 0.05, 0.04, -1, cells=200, with_mode=False, spectrum="tridiagonal-warm").arrays
    ok = dense["status"] == st.OK
    assert ok.sum() == omega.size
    np.testing.assert_allclose(fast["max_re_lambda"][ok], dense["max_re_lambda"][ok], rtol=0, atol=1e-9)
    assert np.array_equal(fast["leading_imag"][ok] > 1e-7, dense["leading_imag"][ok] > 1e-7)
    d = {k: tri.STATS[k] - before[k] for k in tri.STATS}
    assert d["points"] == omega.size and d["warm"] >= 1 and d["warm"] + d["fallback"] <= omega.size


def test_the_default_atlas_equals_the_dense_atlas():
    # a spec naming no spectrum gets the certified path (sweep.spec.DEFAULT_SPECTRUM): every variable of its atlas
    # against the one of the same spec naming "dense", computed unit by unit in this process (both branches, the
    # conservative and a driven case, c1 up to the narrow gap, omega up to the band edge): the same statuses,
    # max Re lambda to 1e-9 with the leading eigenvalue's type, the state's numbers untouched (same Newton)
    import copy

    from sweep.spec import DEFAULT_SPECTRUM, parse_spec
    from tests.conftest import SMALL_SPEC, reference_atlas

    spec = copy.deepcopy(SMALL_SPEC)
    spec["lattice"]["cells"] = 30
    spec["grid"].update(omega={"start": -0.1, "stop": 0.6, "num": 15}, c1=[0.3, 0.6, 0.85, 0.95],
                        h=[0.0, 0.05], gamma=[0.04])
    assert parse_spec(spec).solver.spectrum == DEFAULT_SPECTRUM != "dense"
    fast = reference_atlas(spec)
    spec["solver"]["spectrum"] = "dense"
    dense = reference_atlas(spec)
    ok = dense["status"] == st.OK
    assert np.array_equal(fast["status"], dense["status"]) and ok.sum() >= 80
    assert np.max(np.abs(fast["max_re_lambda"][ok] - dense["max_re_lambda"][ok])) <= 1e-9
    assert np.array_equal(fast["leading_imag"][ok] > 1e-7, dense["leading_imag"][ok] > 1e-7)
    for name in ("power", "newton_iterations", "residual"):
        np.testing.assert_array_equal(fast[name], dense[name])
    unstable = ok & (dense["max_re_lambda"] > 1e-6)
    assert unstable.any() and (ok & ~unstable).any()  # both verdicts are in the set
