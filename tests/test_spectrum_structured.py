"""The structured spectrum path (workers.spectrum_structured) against LAPACK's dense eigenvalues, and the audit.

Independent computations: the pentadiagonal B A against the dense product, the O(M) determinant against
numpy's LU determinant, the certified eigenvalues against ``numpy.linalg.eigvals`` on lines of both branches,
conservative and driven, near the stability boundaries and near the band edge; the audit variable through a
real campaign on a 2-worker LocalCluster.
"""

from __future__ import annotations

import numpy as np
import pytest
import xarray as xr

from tests.conftest import run_sweep, spec_dict, write_spec
from workers import spectrum_structured as ss
from workers import status as st
from workers.states import audit_mask, line_seed, solve_line


def _random_pair(m, seed):
    rng = np.random.default_rng(seed)
    return rng.normal(size=m), rng.normal(size=m), rng.uniform(0.3, 1.0, m - 1)


def test_ba_bands_is_the_product_of_the_tridiagonals():
    a, b, kap = _random_pair(11, 0)
    k = np.diag(kap, 1) + np.diag(kap, -1)
    np.testing.assert_allclose(ss.bands_to_dense(ss.ba_bands(a, b, kap)), (k + np.diag(b)) @ (k + np.diag(a)),
                               rtol=0, atol=1e-14)


@pytest.mark.parametrize("z", [0.37, -1.2, 0.3 + 0.25j, -0.5 - 1e-3j])
def test_banded_determinant_equals_lu_determinant(z):
    a, b, kap = _random_pair(40, 1)
    bands = ss.ba_bands(a, b, kap)
    det_band = ss._kernels()[0]
    w = np.zeros((3, 6), dtype=complex if isinstance(z, complex) else float)
    mant, exp10 = det_band(bands, z, w)
    ref = np.linalg.det(ss.bands_to_dense(bands) - z * np.eye(40))
    assert abs(mant * 10.0**exp10 - ref) <= 1e-10 * abs(ref)


def test_a_wrong_guess_is_never_accepted():
    """Starting values of the wrong type (a real pair where the truth is a complex pair) still give the truth."""
    a, b, kap = _random_pair(30, 2)
    bands = ss.ba_bands(a, b, kap)
    ref = np.linalg.eigvals(ss.bands_to_dense(bands))
    assert np.any(ref.imag != 0)
    tr = ss.Tracker()
    guess = np.sort(ref.real) + 1e-3  # every root real: the complex pairs are of the wrong type
    tr.history = [(0.0, guess, np.zeros(0, complex)), (1.0, guess, np.zeros(0, complex))]
    sigma, _ = ss.structured_sigma(bands, 1.0, tr)
    key = lambda v: np.lexsort((v.imag, v.real))  # noqa: E731
    np.testing.assert_allclose(sigma[key(sigma)], ref[key(ref)], atol=1e-9)


LINES = [  # (c1, h, gamma, branch, cells, omega): conservative and driven, both branches, boundaries, band edge
    (0.6, 0.0, 0.0, 1, 20, np.linspace(0.01, 0.39, 30)),      # up to the band edge nu -> c2 - c1 = 0.4
    (0.45, 0.0, 0.0, 1, 40, np.linspace(0.02, 0.2, 30)),       # finite-size oscillatory instabilities
    (0.6, 0.05, 0.04, -1, 30, np.linspace(0.32, 0.36, 30)),    # across the s = -1 boundary omega ~ 0.3395
    (0.6, 0.05, 0.04, 1, 30, np.linspace(0.05, 0.42, 30)),
    (0.85, -0.05, 0.04, -1, 60, np.linspace(0.0, 0.15, 25)),   # narrow gap, near the band edge
]


@pytest.mark.parametrize("line", LINES, ids=[f"c1={x[0]},h={x[1]},s={x[3]},N={x[4]}" for x in LINES])
def test_structured_equals_dense_on_lines(line):
    c1, h, gamma, branch, cells, omega = line
    dense = solve_line(omega, c1, h, gamma, branch, cells=cells, with_mode=False).arrays
    fast = solve_line(omega, c1, h, gamma, branch, cells=cells, with_mode=False, spectrum="structured").arrays
    ok = dense["status"] == st.OK
    assert ok.sum() >= 10
    np.testing.assert_array_equal(fast["status"], dense["status"])
    np.testing.assert_allclose(fast["max_re_lambda"][ok], dense["max_re_lambda"][ok], rtol=0, atol=1e-9)
    # the type of the leading eigenvalue: real (0) or a complex pair
    assert np.array_equal(fast["leading_imag"][ok] > 1e-7, dense["leading_imag"][ok] > 1e-7)


def test_audit_records_the_difference_at_a_reproducible_random_fraction():
    omega = np.linspace(-0.05, 0.4, 40)
    a = solve_line(omega, 0.6, 0.05, 0.04, -1, cells=20, spectrum="structured", audit_fraction=0.5).arrays
    mask = audit_mask(omega.size, 0.5, line_seed(0.6, 0.05, 0.04, -1))
    ok = a["status"] == st.OK
    assert 5 < (mask & ok).sum() < ok.sum()
    assert np.all(np.isfinite(a["spectrum_audit"][mask & ok]))
    assert np.all(a["spectrum_audit"][mask & ok] <= 1e-9)
    assert np.all(np.isnan(a["spectrum_audit"][~(mask & ok)]))
    none = solve_line(omega, 0.6, 0.05, 0.04, -1, cells=20, spectrum="structured").arrays
    assert np.all(np.isnan(none["spectrum_audit"]))
    np.testing.assert_array_equal(none["max_re_lambda"], a["max_re_lambda"])


def test_phase_mode_is_zero_on_the_structured_path():
    """Conservative: A phi = 0, so sigma = 0 is exact (PHYSICS.md section 5): max Re lambda is 0 where stable."""
    omega = np.linspace(0.01, 0.3, 20)
    a = solve_line(omega, 0.3, 0.0, 0.0, 1, cells=20, spectrum="structured", with_mode=False).arrays
    b = solve_line(omega, 0.3, 0.0, 0.0, 1, cells=20, with_mode=False).arrays
    ok = b["status"] == st.OK
    np.testing.assert_allclose(a["max_re_lambda"][ok], b["max_re_lambda"][ok], atol=1e-9)
    assert np.all(a["max_re_lambda"][ok] >= 0)  # the double zero is there, never split to a negative real part


@pytest.mark.cluster
@pytest.mark.slow
def test_campaign_with_the_structured_spectrum_and_an_audit(tmp_path):
    """A real campaign (CLI, 2 worker processes): the atlas holds spectrum_audit at about the asked fraction."""
    spec = spec_dict(tmp_path / "atlas.zarr")
    spec["solver"].update(spectrum="structured", audit_fraction=0.5)
    proc = run_sweep("run", str(write_spec(tmp_path / "spec.json", spec)), "--workers", "2")
    assert proc.returncode == 0, proc.stderr
    ds = xr.open_zarr(tmp_path / "atlas.zarr")
    status = ds["status"].values
    audit = ds["spectrum_audit"].values
    ok = status == st.OK
    assert "long_name" in ds["spectrum_audit"].attrs
    assert np.all(np.isnan(audit[~ok]))
    n_audited = np.isfinite(audit[ok]).sum()
    assert 0.2 * ok.sum() < n_audited < 0.8 * ok.sum()
    assert np.nanmax(audit) <= 1e-9


def test_sweep_kernels_load_from_numba_disk_cache_in_a_fresh_process():
    """The Weierstrass sweeps are module-level numba functions with ``cache=True``: a second process loads them
    from the disk cache instead of compiling them again (a closure is compiled in every dask worker process)."""
    import subprocess
    import sys

    code = ("import numpy as np\n"
            "from workers import spectrum_structured as ss\n"
            "rng = np.random.default_rng(0)\n"
            "bands = ss.ba_bands(rng.normal(size=9), rng.normal(size=9), np.ones(8))\n"
            "re, cx = np.linspace(-1, 1, 7), np.array([0.1 + 0.5j])\n"
            "ss.sweep(bands, re, cx, np.empty(7), np.empty(1), 9)\n"
            "z = np.linspace(-1, 1, 9) + 0.1j\n"
            "ss.sweep_free(bands, z, np.empty(9), 9)\n"
            "print(sum(ss.sweep.stats.cache_hits.values()),"
            " sum(ss.sweep_free.stats.cache_hits.values()), sum(ss.sweep.stats.cache_misses.values()),"
            " sum(ss.sweep_free.stats.cache_misses.values()))\n")
    for _ in range(2):  # the first run may have to write the cache
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    hits_sweep, hits_free, misses_sweep, misses_free = (int(x) for x in out)
    assert hits_sweep >= 1 and hits_free >= 1
    assert misses_sweep == 0 and misses_free == 0
