"""Linear stability spectra: the phase-locked M x M path and the general 2M x 2M path.

Phase-locked (PHYSICS.md section 2): with psi = zeta_s (phi + x + i y),
dx/dT = A y, dy/dT = -B x - 2 Gamma y, A = K + diag(phi^2) - (nu + 2 s chi), B = K + diag(3 phi^2) - nu,
so with sigma in eig(B A): lambda = -Gamma +- sqrt(Gamma^2 - sigma).

General: the eigenvalues of L = S J_F (eq:linear_stability_problem), dense.

Both report the leading eigenvalue (largest real part; among real parts equal to within
``TIE`` the one closest to the real axis, so that the choice is reproducible) and the localization
of its eigenmode (fraction of its norm on the first quarter of the sites), computed by inverse
iteration with a banded factorization. In the conservative case the phase (gauge) mode is an exact
double zero eigenvalue; round-off would split it by about sqrt(eps) ~ 1e-8, so it is set to zero
exactly (the sigma = 0 of A phi = 0 on the phase-locked path, the two eigenvalues of smallest modulus
on the general path).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import get_lapack_funcs, solve_banded

from workers import spectrum_tridiagonal as _tri
from workers.lattice import Lattice, linearization_banded, linearization_dense
from workers.spectrum_structured import Tracker, ba_bands, bands_to_dense, structured_sigma

__all__ = ["Spectrum", "phase_locked_spectrum", "general_spectrum", "leading_index", "TIE", "SPECTRUM_METHODS",
           "Tracker"]

# how sigma in eig(B A) is computed on the phase-locked path: LAPACK's dense eigenvalues (the reference), the
# O(M^2) tridiagonal reduction with a certified max Re lambda of workers.spectrum_tridiagonal, or the
# simultaneous iteration of workers.spectrum_structured (both dense where they cannot certify)
SPECTRUM_METHODS = ("dense", "tridiagonal", "tridiagonal-warm", "structured")

TIE = 1e-9


@dataclass
class Spectrum:
    eigenvalues: np.ndarray  # all eigenvalues lambda (2M, complex)
    leading: complex
    mode: np.ndarray | None  # eigenmode of the leading eigenvalue in (x, y) / (du, dv) site order, (2, M) complex
    mode_localization: float

    @property
    def max_re_lambda(self) -> float:
        return float(self.leading.real)


def leading_index(lam: np.ndarray) -> int:
    """Index of the rightmost eigenvalue; ties within TIE go to the smallest |Im|."""
    re = lam.real
    top = re.max()
    cand = np.flatnonzero(re >= top - TIE)
    absim = np.abs(lam.imag[cand])
    best = cand[absim <= absim.min() + TIE]
    return int(best[np.argmax(lam.imag[best])])  # of a conjugate pair, the one with Im >= 0


def _fix_phase(mode: np.ndarray) -> np.ndarray:
    """Rotate an eigenvector so that its largest component is real and positive (a reproducible phase and sign)."""
    flat = mode.ravel()
    j = int(np.argmax(np.abs(flat)))
    if not np.isfinite(flat[j]) or flat[j] == 0:
        return mode
    return mode * (abs(flat[j]) / flat[j])


def _localization(mode: np.ndarray, quarter: int) -> float:
    w = np.abs(mode[0]) ** 2 + np.abs(mode[1]) ** 2
    tot = w.sum()
    return float(w[:quarter].sum() / tot) if tot > 0 else float("nan")


_ZGBTRF, _ZGBTRS = get_lapack_funcs(("gbtrf", "gbtrs"), dtype=np.complex128)


def _inverse_iteration(ab: np.ndarray, bands: tuple[int, int], shift: complex, n: int, iters: int = 3) -> np.ndarray:
    """Eigenvector of the banded matrix for the eigenvalue nearest ``shift``: one banded LU, ``iters`` solves."""
    lower, upper = bands
    a = np.zeros((2 * lower + upper + 1, n), dtype=complex)
    a[lower:] = ab
    a[lower + upper] -= shift * (1 + 1e-11) + 1e-13  # keep the shifted matrix just off singular
    lu, piv, info = _ZGBTRF(a, lower, upper, overwrite_ab=1)
    if info != 0:
        return np.full(n, np.nan, dtype=complex)
    k = np.arange(n)
    v = (np.cos(0.7 * k + 0.3) + 1j * np.sin(1.3 * k + 0.1)).reshape(n, 1)  # a generic start vector
    for _ in range(iters):
        v, info = _ZGBTRS(lu, lower, upper, v, piv, overwrite_b=1)
        nv = np.linalg.norm(v)
        if info != 0 or not np.isfinite(nv) or nv == 0:
            return np.full(n, np.nan, dtype=complex)
        v /= nv
    return v[:, 0]


def _ab_from_bands(bands: np.ndarray) -> np.ndarray:
    """LAPACK banded storage (2 sub-, 2 super-diagonals) ``ab[2 + i - j, j]`` of the pentadiagonal B A."""
    m = bands.shape[0]
    ab = np.zeros((5, m))
    for k in range(-2, 3):
        if k >= 0:
            ab[2 - k, k:] = bands[: m - k, k + 2]
        else:
            ab[2 - k, : m + k] = bands[-k:, k + 2]
    return ab


def phase_locked_spectrum(phi: np.ndarray, lat: Lattice, nu: float, chi: float, gamma: float, branch: int,
                          with_mode: bool = True, *, method: str = "dense", tracker: Tracker | None = None
                          ) -> Spectrum:
    """Spectrum of the phase-locked state ``zeta_s phi`` (PHYSICS.md section 2).

    lambda = -Gamma +- sqrt(Gamma^2 - sigma), sigma in eig(B A).

    ``method`` picks how sigma in eig(B A) is computed (:data:`SPECTRUM_METHODS`): ``"dense"`` is LAPACK's
    eigenvalues of the M x M matrix (the reference); ``"tridiagonal"`` the O(M^2) structure-preserving
    reduction of :mod:`workers.spectrum_tridiagonal` with max Re lambda certified to 1e-10 against B A itself
    (dense where it cannot certify; with a ``tracker``, dense at once deep in a run of hopeless points of the line,
    ``workers.spectrum_tridiagonal.HopelessStreak``); ``"tridiagonal-warm"`` the same with the warm start of the
    hopeless points from the line's previous spectra (``warm=True`` of ``workers.spectrum_tridiagonal.line_sigma``,
    same certificate: a wrong start is only refused); ``"structured"`` is the certified simultaneous iteration
    of :mod:`workers.spectrum_structured`, warm-started from ``tracker`` (the previous points of the same
    omega line), dense where it cannot certify. Both return all 2M eigenvalues. The leading eigenmode comes
    from inverse iteration with a banded LU of B A (O(M)), whatever the method.
    """
    if method not in SPECTRUM_METHODS:
        raise ValueError(f"`method` must be one of {SPECTRUM_METHODS} (got {method!r}).")
    p2 = phi * phi
    a_diag = p2 - (nu + 2 * branch * chi)
    b_diag = 3 * p2 - nu
    bands = ba_bands(a_diag, b_diag, lat.kappa)
    if method == "dense":
        sigma = np.linalg.eigvals(bands_to_dense(bands))
    elif method in ("tridiagonal", "tridiagonal-warm"):
        # not certified (nor from a warm start: "tridiagonal-warm", or workers.spectrum_tridiagonal.WARM_START), or
        # skipped deep in a run of hopeless points: the reference path, computed by line_sigma so that its
        # spectrum starts the next point
        sigma = _tri.line_sigma(a_diag, b_diag, lat.kappa, bands, gamma, exact_zero=chi == 0.0,
                                streak=tracker.hopeless if tracker is not None else None, nu=nu,
                                dense=lambda: np.linalg.eigvals(bands_to_dense(bands)),
                                warm=True if method == "tridiagonal-warm" else None)
    else:
        sigma, _ = structured_sigma(bands, nu, tracker)
    if chi == 0.0:
        # A phi = 0 exactly: the phase mode has sigma = 0
        j = int(np.argmin(np.abs(sigma)))
        if abs(sigma[j]) < 1e-8 * max(1.0, float(np.abs(bands).max())):
            sigma[j] = 0.0
    root = np.sqrt(gamma * gamma - sigma.astype(complex))
    lam_plus = -gamma + root
    lam = np.concatenate([lam_plus, -gamma - root])
    j = leading_index(lam_plus)
    leading = complex(lam_plus[j])
    mode = None
    mloc = float("nan")
    if with_mode:
        y = _inverse_iteration(_ab_from_bands(bands), (2, 2), sigma[j], lat.sites)
        if abs(leading) > 1e-8:
            x = (lat.apply_k(y) + a_diag * y) / leading
        else:
            bb = np.zeros((3, lat.sites))
            bb[0, 1:] = lat.kappa
            bb[1] = b_diag
            bb[2, :-1] = lat.kappa
            try:
                x = -(leading + 2 * gamma) * solve_banded((1, 1), bb, y, check_finite=False)
            except (np.linalg.LinAlgError, ValueError):
                x = np.zeros_like(y)
            if not np.all(np.isfinite(x)) or np.linalg.norm(x) > 1e8 * np.linalg.norm(y):
                x = np.zeros_like(y)
        mode = _fix_phase(np.vstack([x, y]))
        mloc = _localization(mode, lat.quarter)
    return Spectrum(lam, leading, mode, mloc)


def general_spectrum(x: np.ndarray, lat: Lattice, omega: float, gamma: float, h: float,
                     with_mode: bool = True) -> Spectrum:
    lin = linearization_dense(x, lat, omega, gamma, h)
    lam = np.linalg.eigvals(lin)
    if gamma == 0.0 and h == 0.0:
        small = np.argsort(np.abs(lam))[:2]
        if np.all(np.abs(lam[small]) < 1e-5):
            lam[small] = 0.0
    j = leading_index(lam)
    leading = complex(lam[j])
    mode = None
    mloc = float("nan")
    if with_mode:
        v = _inverse_iteration(linearization_banded(x, lat, omega, gamma, h), (3, 3), leading, x.size)
        mode = _fix_phase(np.vstack([v[0::2], v[1::2]]))
        mloc = _localization(mode, lat.quarter)
    return Spectrum(lam, leading, mode, mloc)
