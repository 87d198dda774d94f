"""All eigenvalues of B A (A, B symmetric tridiagonal) in O(M^2), certified, tracked along an omega line.

The phase-locked stability problem (PHYSICS.md section 2, eq:linear_stability_problem reduced) needs
sigma in eig(B A), lambda = -Gamma +- sqrt(Gamma^2 - sigma). For the gap (edge) solitons of this lattice
neither A nor B is definite: both carry the lower band as about M/2 negative eigenvalues, so the
Hamiltonian-Krein count n(A) + n(B) is about M and the lower-band modes (negative Krein signature) overlap
the upper-band ones (positive) over the whole band range in sigma. The complex sigma that matter (the
finite-size oscillatory instabilities of PHYSICS.md section 5) can appear anywhere in that range, so no
"few dangerous eigenvalues" shortcut is safe; inertia gives only *signed* counts (positive minus negative
type) of real eigenvalues, never the number of complex ones. This module therefore computes **all** M
eigenvalues, but in O(M) per eigenvalue instead of LAPACK's O(M^3) dense Hessenberg QR:

* B A is pentadiagonal; det(B A - z I) is evaluated in O(M) by a banded LU with partial pivoting
  (real arithmetic at real z, complex elsewhere), kept as mantissa and power-of-two exponent.
* The roots are found by the Weierstrass (Durand-Kerner) simultaneous iteration
  z_i <- z_i - W_i, W_i = q(z_i) / prod_{j != i} (z_i - z_j), q(z) = det(z I - B A), kept conjugate-
  symmetric (real roots stay real; complex ones are iterated in the upper half plane with their mirror).
  Along an omega line the previous points' roots, linearly extrapolated in nu, are the starting values,
  so two or three sweeps (each O(M^2)) suffice; a line's first point takes LAPACK's dense eigenvalues.
* **Certificate** (Braess-Hadeler / Carstensen inclusion theorem for Weierstrass corrections): the union
  of the disks |z - z_i| <= M |W_i| contains every eigenvalue, and a connected component of k disks holds
  exactly k of them. A point is accepted only when every radius is below ``RTOL`` times the spectral scale;
  then no eigenvalue (in particular no unstable one) can lie outside the computed set by more than that
  radius. Otherwise (a near-collision of two roots, which converges slowly, or a real pair that became
  complex) the pair is re-seeded as the other type and the sweeps continue; if that fails too, the point
  is computed densely. Counts of what happened are kept in :data:`STATS`.

The certificate is exact up to the rounding of the O(M) determinant evaluations, the same assumption as
any floating-point eigenvalue solver makes about its backward error.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from workers.spectrum_tridiagonal import HopelessStreak, _renorm, det_band

__all__ = ["ba_bands", "bands_to_dense", "Tracker", "structured_sigma", "STATS", "RTOL", "MAX_SWEEPS"]

RTOL = 1e-11  # accepted inclusion radius, relative to max(1, max |sigma|)
MAX_SWEEPS = 8
CONSTRAINED_SWEEPS = 4
STATS = {"points": 0, "dense_start": 0, "dense_fallback": 0, "sweeps": 0, "free": 0}


def ba_bands(a_diag: np.ndarray, b_diag: np.ndarray, kappa: np.ndarray) -> np.ndarray:
    """The five diagonals of B A for A = K + diag(a_diag), B = K + diag(b_diag), K tridiagonal with ``kappa``.

    Row ``r`` of the result is (BA)[r, r-2], (BA)[r, r-1], (BA)[r, r], (BA)[r, r+1], (BA)[r, r+2]
    (zero outside the matrix): shape (M, 5).
    """
    m = a_diag.size
    kp = np.zeros(m + 1)  # kp[r] = kappa between sites r-1 and r (0 outside)
    kp[1:m] = kappa
    left, right = kp[:m], kp[1:]  # bond to the left / right of site r
    out = np.zeros((m, 5))
    out[:, 2] = b_diag * a_diag + left * left + right * right
    out[:-1, 3] = right[:-1] * (b_diag[:-1] + a_diag[1:])
    out[1:, 1] = left[1:] * (a_diag[:-1] + b_diag[1:])
    out[:-2, 4] = right[:-2] * right[1:-1]
    out[2:, 0] = left[2:] * left[1:-1]
    return out


def bands_to_dense(bands: np.ndarray) -> np.ndarray:
    m = bands.shape[0]
    out = np.zeros((m, m))
    r = np.arange(m)
    for k in range(-2, 3):
        sel = (r + k >= 0) & (r + k < m)
        out[r[sel], r[sel] + k] = bands[sel, k + 2]
    return out


# the Weierstrass sweeps at module level, so that numba's disk cache holds them (closures were compiled again
# in every dask worker process); the determinant det(BA - z I) by a banded LU is the tridiagonal path's kernel
@njit(cache=True, error_model="numpy")
def sweep(bands, re, cx, rw, cw, m_total):
    """One Gauss-Seidel Weierstrass sweep over the real roots ``re`` and the upper-half roots ``cx``.

    Writes |W_i| into ``rw`` / ``cw`` and updates the roots in place. ``m_total`` = M.
    The sign: q(z) = det(zI - BA) = (-1)^M det(BA - zI).
    """
    sgn = -1.0 if m_total % 2 == 1 else 1.0
    wr = np.zeros((3, 6))
    wc = np.zeros((3, 6), dtype=np.complex128)
    nr = re.size
    nc = cx.size
    for i in range(nr):
        x = re[i]
        m, e = det_band(bands, x, wr)
        m = m * sgn
        # divide by prod_{j != i} (x - re_j) * prod_k |x - cx_k|^2
        for j in range(nr):
            if j != i:
                m = m / (x - re[j])
                if abs(m) > 1e150 or abs(m) < 1e-150:
                    if m == 0:
                        break
                    m, e = _renorm(m, e)
        for j in range(nc):
            d = x - cx[j]
            m = m / (d.real * d.real + d.imag * d.imag)
            if abs(m) > 1e150 or abs(m) < 1e-150:
                if m == 0:
                    break
                m, e = _renorm(m, e)
        wv = m * 10.0 ** e if e > -300 else 0.0
        if not np.isfinite(wv):
            wv = 1e300
        re[i] = x - wv
        rw[i] = abs(wv)
    for i in range(nc):
        z = cx[i]
        m, e = det_band(bands, z, wc)
        m = m * sgn
        for j in range(nr):
            m = m / (z - re[j])
            m, e = _renorm(m, e)
        for j in range(nc):
            if j != i:
                m = m / ((z - cx[j]) * (z - np.conj(cx[j])))
                m, e = _renorm(m, e)
        m = m / (z - np.conj(z))
        m, e = _renorm(m, e)
        wv = m * 10.0 ** e if e > -300 else 0.0j
        if not np.isfinite(wv.real) or not np.isfinite(wv.imag):
            wv = 1e300 + 0j
        cx[i] = z - wv
        cw[i] = abs(wv)


@njit(cache=True, error_model="numpy")
def sweep_free(bands, z, zw, m_total):
    """One Gauss-Seidel Weierstrass sweep over M free complex approximations ``z`` (no symmetry imposed)."""
    sgn = -1.0 if m_total % 2 == 1 else 1.0
    wc = np.zeros((3, 6), dtype=np.complex128)
    n = z.size
    for i in range(n):
        zi = z[i]
        m, e = det_band(bands, zi, wc)
        m = m * sgn
        for j in range(n):
            if j != i:
                m = m / (zi - z[j])
                a = abs(m.real) + abs(m.imag)
                if a > 1e150 or a < 1e-150:
                    if a == 0:
                        break
                    m, e = _renorm(m, e)
        wv = m * 10.0 ** e if e > -300 else 0.0j
        if not (np.isfinite(wv.real) and np.isfinite(wv.imag)):
            wv = 1e300 + 0j
        z[i] = zi - wv
        zw[i] = abs(wv)


def _kernels():
    """The compiled kernels (det_band, sweep, sweep_free); numba's disk cache makes this cheap after the first
    process."""
    return det_band, sweep, sweep_free


class Tracker:
    """Roots of the previous points of one omega line (in order of increasing nu): the starting values."""

    def __init__(self):
        self.history: list[tuple[float, np.ndarray, np.ndarray]] = []  # (nu, real roots, upper-half roots)
        self.hopeless = HopelessStreak()  # the tridiagonal path's run of hopeless points on this line

    def guess(self, nu: float) -> tuple[np.ndarray, np.ndarray] | None:
        if len(self.history) < 2:
            return None
        nu1, r1, c1 = self.history[-1]
        nu0, r0, c0 = self.history[-2]
        if r0.size != r1.size or nu1 == nu0:
            return r1.copy(), c1.copy()
        t = (nu - nu1) / (nu1 - nu0)
        r = r1 + t * (r1 - r0)
        c = c1 + t * (c1 - c0)
        # the extrapolation must not push a complex root across the real axis
        c = np.where(c.imag > 0, c, c.real + 1j * np.abs(c1.imag))
        return r, c

    def push(self, nu: float, r: np.ndarray, c: np.ndarray) -> None:
        # sorted, so that consecutive points pair up root by root (real roots of a generic one-parameter
        # family do not cross: they meet only to leave the axis as a complex pair)
        self.history = [*self.history[-1:], (nu, np.sort(r), c[np.argsort(c.real)])]


def _split(sigma: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Real roots and upper-half-plane roots of a conjugate-symmetric set from LAPACK."""
    re = sigma.real[sigma.imag == 0].astype(float)
    up = sigma[sigma.imag > 0].astype(complex)
    return re, up


def _dense(bands: np.ndarray) -> np.ndarray:
    return np.linalg.eigvals(bands_to_dense(bands))


def structured_sigma(bands: np.ndarray, nu: float, tracker: Tracker | None) -> tuple[np.ndarray, bool]:
    """All eigenvalues of the pentadiagonal B A given by ``bands`` (:func:`ba_bands`).

    Returns ``(sigma, certified)``: ``sigma`` holds M values (reals, then the upper-half roots, then their
    conjugates); ``certified`` is False when the point fell back to (or started from) LAPACK's dense
    eigenvalues. ``tracker`` (may be None) carries the line's previous roots and is updated.
    """
    m = bands.shape[0]
    STATS["points"] += 1
    guess = tracker.guess(nu) if tracker is not None else None
    if guess is None or guess[0].size + 2 * guess[1].size != m:
        sigma = _dense(bands)
        STATS["dense_start"] += 1
        if tracker is not None:
            tracker.push(nu, *_split(sigma))
        return sigma, False
    _, sweep, sweep_free = _kernels()
    scale = max(1.0, float(np.abs(bands).sum(axis=1).max()))
    tol = RTOL * scale / m  # radius M |W| <= RTOL * scale
    out = _constrained(sweep, bands, guess, tol, m)
    if out is None:
        out = _free(sweep_free, bands, guess, tol, m)
    if out is None:
        sigma = _dense(bands)
        STATS["dense_fallback"] += 1
        if tracker is not None:
            tracker.push(nu, *_split(sigma))
        return sigma, False
    re, cx = out
    if tracker is not None:
        tracker.push(nu, re, cx)
    return np.concatenate([re, cx, np.conj(cx)]), True


def _constrained(sweep, bands, guess, tol, m):
    """Real roots stay real, complex ones keep their mirror: real arithmetic for the real ones (fast).

    Fails (None) when the guess has the wrong number of real roots (a collision between two points):
    the iteration then stalls or diverges within a few sweeps.
    """
    re, cx = guess[0].astype(float).copy(), guess[1].astype(complex).copy()
    last = np.inf
    for _ in range(CONSTRAINED_SWEEPS):
        rw = np.empty(re.size)
        cw = np.empty(cx.size)
        sweep(bands, re, cx, rw, cw, m)
        STATS["sweeps"] += 1
        wmax = max(rw.max(initial=0.0), cw.max(initial=0.0))
        if not np.isfinite(wmax):
            return None
        if wmax <= tol:
            if np.all(np.isfinite(re)) and np.all(np.isfinite(cx)) and np.all(cx.imag > 0):
                return re, cx
            return None
        if wmax > last:  # not converging: the types changed
            return None
        last = wmax
    return None


def _free(sweep_free, bands, guess, tol, m):
    """All M approximations free in the complex plane (complex arithmetic): real pairs may split and
    complex pairs may land on the real axis. Real guesses are pushed off the axis by alternating signs."""
    re, cx = guess
    order = np.argsort(re)
    off = np.empty(re.size)
    off[order] = np.where(np.arange(re.size) % 2 == 0, 1.0, -1.0)
    z = np.concatenate([re + 1e-6j * off * max(1.0, float(np.abs(re).max(initial=1.0))), cx, np.conj(cx)])
    STATS["free"] += 1
    zw = np.empty(m)
    for _ in range(MAX_SWEEPS):
        sweep_free(bands, z, zw, m)
        STATS["sweeps"] += 1
        if not np.all(np.isfinite(zw)):
            return None
        if zw.max() <= tol:
            break
    else:
        return None
    rad = m * zw
    real = np.abs(z.imag) <= rad + 1e-14
    up = z[~real & (z.imag > 0)]
    down = z[~real & (z.imag < 0)]
    if up.size != down.size:
        return None
    return z.real[real].copy(), up.copy()
