"""All eigenvalues of B A (A, B symmetric tridiagonal) in O(M^2): a structure-preserving tridiagonal reduction.

The phase-locked stability problem (PHYSICS.md section 2) needs sigma in eig(B A), with A, B symmetric
tridiagonal and neither definite. This module computes all M eigenvalues in O(M^2) instead of LAPACK's
O(M^3) dense Hessenberg QR, in four steps (numba kernels):

1. **Factor** one of the two tridiagonals as F = R J R^T (R = L |D|^(1/2) lower bidiagonal from the
   LDL^T factorization without pivoting, J = sign(D)). sigma(B A) = sigma(A B), and the factorization may be
   run from either end (a reversal of the site order), so four candidates (A or B, top-down or bottom-up) are
   formed in O(M) and the one with the smallest element growth max_i (|L||D||L|^T)_ii / max |F_ij| is used.
   Then, with G the other tridiagonal, G F = G R J R^T is similar to S J, S = R^T G R **symmetric
   pentadiagonal**: sigma(B A) are the eigenvalues of the symmetric indefinite pencil (S, J).
2. **Reduce** (S, J) to (T, J~), T symmetric tridiagonal, J~ a signature, by bulge chasing (the band
   reduction of Schwarz/Rutishauser) with J-orthogonal 2 x 2 transformations: Givens rotations where the two
   signs agree, hyperbolic rotations where they differ (with a swap of the two signs when the element to zero
   is the larger one) -- Tisseur, "Tridiagonal-diagonal reduction of symmetric indefinite pairs", SIAM J.
   Matrix Anal. Appl. 26 (2004) 215-232. About M^2/4 rotations of O(1) work each. The condition number of the
   worst hyperbolic rotation is kept; above ``MAX_HYPERBOLIC_COND`` the point is given up (dense fallback).
3. **Eigenvalues** of the real tridiagonal J~ T (diagonal d_i, products of the off-diagonals e2_i, negative
   where the two signs differ), which is diagonally similar to a complex symmetric tridiagonal: the rational
   (square-root free) QL iteration of EISPACK's TQLRAT run in complex arithmetic (as Cullum and Willoughby's
   CMTQL1 runs TQL1), O(M) per iteration, about two iterations per eigenvalue.
4. **Certificate against B A itself.** The hyperbolic rotations are often ill-conditioned here (1e4 to 1e6
   on the edge-soliton lines), and the complex QL is not backward stable, so steps 1-3 give eigenvalues good
   to only 1e-9 .. 1e-6. They are paired into reals and conjugate pairs and checked against det(z - B A) of
   the pentadiagonal B A (a banded LU, O(M) per evaluation, real arithmetic at real z) by the Weierstrass
   corrections W_i = q(z_i) / prod_{j != i} (z_i - z_j): the union of the disks |z - z_i| <= M |W_i| holds
   every eigenvalue of B A, and a component of k disks holds exactly k (the inclusion theorem of
   Braess-Hadeler / Carstensen). From the disks follows an upper bound of max Re lambda over all eigenvalues
   (:func:`_bounds`); the roots whose disks could lift it by more than ``LAMBDA_TOL`` = 1e-10, or leave the
   leading eigenvalue's type open, are polished by Weierstrass steps (quadratic convergence), the other
   corrections updated exactly in O(M) per moved root. :func:`certified_sigma` returns the eigenvalues only
   with that bound met; otherwise None, and ``workers.stability`` computes the point densely (counted in
   :data:`STATS`). So no eigenvalue of B A, unstable or not, can be missed by more than the bound: far from
   the leading one the roots may be coarse (their disks are then large, but far below the top).

Opt-in (``WARM_START``, off by default): a point of an omega line whose reduction is hopeless (or skipped deep
in a hopeless run) is first tried from roots predicted from the line's two previous full spectra
(:func:`predict_roots`) through the same certificate (:func:`warm_sigma`); only the starting values differ, so a
wrong prediction is refused, never accepted (docs/spectra.md, "Warm start of the hopeless points").

The certificate is exact up to the rounding of the O(M) determinant evaluations, the assumption any
floating-point eigensolver makes about its backward error. :func:`tridiagonal_sigma` (steps 1-3, then the
same test against the tridiagonal's own characteristic polynomial) is kept as a diagnostic of the reduction.
"""

from __future__ import annotations

import numpy as np
from numba import njit

__all__ = ["certified_sigma", "line_sigma", "tridiagonal_sigma", "warm_sigma", "predict_roots", "HopelessStreak",
           "LAMBDA_TOL", "MAX_GROWTH", "MAX_HYPERBOLIC_COND", "STATS", "FAIL_REASONS", "WARM_START"]

MAX_GROWTH = 1e6  # largest accepted element growth of the LDL^T factorization
# largest accepted condition number of one hyperbolic rotation: only a breakdown guard, the certificate checks the rest
MAX_HYPERBOLIC_COND = 1e12
MAX_QL_ITER = 40  # QL iterations per eigenvalue before giving up
# QL deflates an off-diagonal below this times the norm: the deflated eigenvalues move by about its square over
# the gap (rational QL), and the Weierstrass polish against B A fixes the rest
QL_DEFLATE = 1e-9
TRACE_RTOL = 1e-9  # the trace identities, relative to M * scale (scale**2 for the squares)
LAMBDA_TOL = 1e-10  # max Re lambda is certified to this (absolute)
PAIR_TOL = 1e-8  # |Im z| below this (relative) makes a QL eigenvalue a real root
MAX_POLISH = 10  # rounds of Weierstrass steps on the roots that matter
MAX_POLISHED = 64  # more roots to polish than this in one round: one full Jacobi step instead
MAX_CANDIDATES = 4  # factorizations tried (A or B, from either end, by increasing growth) before the dense fallback
HOPELESS = 0.25  # more than this fraction of the roots open after the first disks: try the next candidate at once
# Along one omega line the hopeless points come in one run at the high-nu end (the narrow-gap lines, c1 >= 0.8 at
# 200 cells): after HOPELESS_STREAK hopeless points in a row the O(M^2) attempt is skipped (the point goes straight
# to the dense path), except at every HOPELESS_RETRY-th point of the streak, so a line that becomes certifiable again
# is picked up. Only the cost changes: a skipped point is computed by the reference path.
HOPELESS_STREAK = 2
HOPELESS_RETRY = 4
# Warm start (the narrow-gap lines): where the reduction is hopeless or skipped, the point's roots are predicted from
# the full spectra of the line's two previous points (matched by an assignment, extrapolated linearly in nu) and run
# through the same certificate (_certify, without the hopeless exit, with damped full Weierstrass steps). Only the
# starting values change: a wrong prediction is refused like any other, never accepted. Opt-in (off by default):
# measured on the narrow-gap lines it certifies part of the hopeless points only (docs/spectra.md, "Warm start").
WARM_START = False
WARM_POLISH = 40  # rounds of the certificate's polish from a warm start (the last few roots converge linearly)
WARM_STALL = 6  # more than MAX_POLISHED roots still open after this many rounds: the warm start is refused
WARM_DAMP = 0.4  # a full step moves a root by at most this times the distance to its nearest neighbour
WARM_FAIL_STREAK = 2  # after this many refused warm starts in a row, only every HOPELESS_RETRY-th point tries one

# return codes of the kernel
OK, FAIL_GROWTH, FAIL_HYPERBOLIC, FAIL_QL, FAIL_PAIRING, FAIL_TRACE = 0, 1, 2, 3, 4, 5
FAIL_REASONS = {FAIL_GROWTH: "growth", FAIL_HYPERBOLIC: "hyperbolic", FAIL_QL: "ql", FAIL_PAIRING: "pairing",
                FAIL_TRACE: "trace"}
STATS = {"points": 0, "fallback": 0, "growth": 0, "hyperbolic": 0, "ql": 0, "pairing": 0, "trace": 0,
         "radius": 0, "hopeless": 0, "skipped": 0, "warm": 0, "warm_refused": 0}
# "warm": points certified from a warm start (not fallbacks); "warm_refused": warm starts tried and refused (those
# points are fallbacks, counted under the reason of their cold attempt, or "skipped")

# the O(M) determinant of workers.spectrum_structured, at module level here so that numba's disk cache
# holds it (closures are compiled again in every process)
@njit(cache=True, error_model="numpy")
def _renorm(m, e):
    a = abs(m.real) + abs(m.imag)
    if a > 1e150:
        return m * 1e-150, e + 150
    if a < 1e-150 and a > 0:
        return m * 1e150, e - 150
    return m, e

@njit(cache=True, error_model="numpy")
def det_band(bands, z, w):
    """det(BA - z I) = m * 10^e by a banded LU with partial pivoting (lower 2, upper 2 -> 4).

    ``w`` is a (3, 6) work array of z's dtype: the active rows, columns k..k+5.
    """
    n = bands.shape[0]
    w[:] = 0
    nact = min(3, n)
    for i in range(nact):
        # row i, columns 0..4 relative to k = 0: entry at column c is bands[i, c - i + 2]
        for c in range(5):
            off = c - i
            if -2 <= off <= 2 and c < n:
                w[i, c] = bands[i, off + 2]
        w[i, i] -= z
    m = 1.0 + 0.0 * z
    e = 0
    for k in range(n):
        # pivot among the active rows by |column k|
        p = 0
        best = abs(w[0, 0])
        for i in range(1, nact):
            v = abs(w[i, 0])
            if v > best:
                best = v
                p = i
        if p != 0:
            for c in range(6):
                t = w[0, c]
                w[0, c] = w[p, c]
                w[p, c] = t
            m = -m
        piv = w[0, 0]
        if piv == 0:
            return 0.0 * m, 0
        m = m * piv
        m, e = _renorm(m, e)
        inv = 1.0 / piv
        for i in range(1, nact):
            f = w[i, 0] * inv
            if f != 0:
                for c in range(1, 5):
                    w[i, c] -= f * w[0, c]
        # shift: rows 1.. become 0.., columns left by one; load row k + 3
        for i in range(1, nact):
            for c in range(5):
                w[i - 1, c] = w[i, c + 1]
            w[i - 1, 5] = 0
        nact -= 1
        r = k + 3
        if r < n:
            for c in range(6):
                w[nact, c] = 0
            # relative to the new k' = k + 1: row r's column r - 2 sits at index 0
            for c in range(5):
                col = r - 2 + c
                if col < n:
                    w[nact, c] = bands[r, c]
            w[nact, 2] -= z
            nact += 1
    return m, e


@njit(cache=True)
def ldl(f, kap):
    """LDL^T of the symmetric tridiagonal (diag f, off kap): pivots d, multipliers l, element growth."""
    m = f.size
    d = np.empty(m)
    lm = np.zeros(m)
    d[0] = f[0]
    big = 0.0
    for i in range(m):
        big = max(big, abs(f[i]))
    for i in range(m - 1):
        big = max(big, abs(kap[i]))
    grow = abs(d[0])
    for i in range(m - 1):
        if d[i] == 0.0:
            return d, lm, np.inf
        lm[i] = kap[i] / d[i]
        d[i + 1] = f[i + 1] - lm[i] * kap[i]
        g = abs(d[i + 1]) + lm[i] * lm[i] * abs(d[i])
        if g > grow:
            grow = g
    return d, lm, grow / max(big, 1e-300)

@njit(cache=True)
def rotate(s, p, g11, g12, g21, g22):
    """S <- G^T S G in the plane (p, p + 1); ``s`` is the lower band, s[i, k] = S[i, i - k], k = 0..3."""
    m = s.shape[0]
    q = p + 1
    # the 2 x 2 block
    a = s[p, 0]
    b = s[q, 1]
    c = s[q, 0]
    # G^T [[a, b], [b, c]] G
    t11 = g11 * a + g21 * b
    t12 = g11 * b + g21 * c
    t21 = g12 * a + g22 * b
    t22 = g12 * b + g22 * c
    s[p, 0] = t11 * g11 + t12 * g21
    s[q, 1] = t11 * g12 + t12 * g22
    s[q, 0] = t21 * g12 + t22 * g22
    # columns p, q in the rows above (S[p, i], S[q, i], i < p) ...
    for i in range(max(0, p - 3), p):
        x = s[p, p - i]
        y = s[q, q - i] if q - i <= 3 else 0.0
        s[p, p - i] = g11 * x + g21 * y
        if q - i <= 3:
            s[q, q - i] = g12 * x + g22 * y
    # ... and in the rows below (S[i, p], S[i, q], i > q)
    for i in range(q + 1, min(m, p + 4)):
        x = s[i, i - p]
        y = s[i, i - q]
        s[i, i - p] = g11 * x + g21 * y
        s[i, i - q] = g12 * x + g22 * y

@njit(cache=True)
def zero(s, sig, p, col):
    """Zero S[p + 1, col] against S[p, col] by a J-orthogonal rotation in the plane (p, p + 1).

    Returns the condition number of the rotation (1 for a Givens rotation), inf on breakdown.
    """
    q = p + 1
    x = s[p, p - col]
    y = s[q, q - col]
    if y == 0.0:
        return 1.0
    if sig[p] == sig[q]:
        r = np.hypot(x, y)
        c = x / r
        sn = y / r
        rotate(s, p, c, -sn, sn, c)
        s[p, p - col] = r
        s[q, q - col] = 0.0
        return 1.0
    ax = abs(x)
    ay = abs(y)
    if ax == ay:
        return np.inf
    if ax > ay:
        t = -y / x
        ch = 1.0 / np.sqrt((1.0 - t) * (1.0 + t))
        sh = t * ch
        rotate(s, p, ch, sh, sh, ch)
        s[p, p - col] = ch * x + sh * y
    else:
        t = -x / y
        ch = 1.0 / np.sqrt((1.0 - t) * (1.0 + t))
        sh = t * ch
        rotate(s, p, sh, ch, ch, sh)
        s[p, p - col] = sh * x + ch * y
        tmp = sig[p]
        sig[p] = sig[q]
        sig[q] = tmp
    s[q, q - col] = 0.0
    at = abs(t)
    return (1.0 + at) / (1.0 - at)

@njit(cache=True)
def reduce_pencil(s, sig, max_cond):
    """(S, J) pentadiagonal-diagonal -> (T, J~) tridiagonal-diagonal by bulge chasing, in place."""
    m = s.shape[0]
    worst = 1.0
    for k in range(m - 2):
        # zero S[k + 2, k] in the plane (k + 1, k + 2), then chase the bulge S[c + 3, c] down
        if s[k + 2, 2] == 0.0:
            continue
        kc = zero(s, sig, k + 1, k)
        if kc > worst:
            worst = kc
            if worst > max_cond:
                return worst
        c = k + 1
        while c + 3 < m:
            if s[c + 3, 3] == 0.0:
                break
            kc = zero(s, sig, c + 2, c)
            if kc > worst:
                worst = kc
                if worst > max_cond:
                    return worst
            c += 2
    return worst

@njit(cache=True)
def tqlrat(d, e2, max_iter):
    """Eigenvalues of the tridiagonal with diagonal d and squared off-diagonals e2 (e2[i] couples i, i+1),
    complex arithmetic, EISPACK TQLRAT. In place on d; returns False if an eigenvalue did not converge."""
    n = d.size
    e = np.empty(n, dtype=np.complex128)
    for i in range(n - 1):
        e[i] = e2[i]
    e[n - 1] = 0.0
    f = 0.0 + 0.0j
    t = 0.0
    machep = QL_DEFLATE
    b = 0.0
    c = 0.0
    for ll in range(n):
        j = 0
        h = abs(d[ll]) + np.sqrt(abs(e[ll]))
        if t < h:
            t = h
            b = t * machep
            c = b * b
        m = ll
        while m < n - 1:
            if abs(e[m]) <= c:
                break
            m += 1
        if m != ll:
            while True:
                if j == max_iter:
                    return False
                j += 1
                l1 = ll + 1
                s = np.sqrt(e[ll])
                g = d[ll]
                p = (d[l1] - g) / (2.0 * s)
                r = np.sqrt(p * p + 1.0)
                # the sign of r that makes |p + r| the larger
                if (p.real * r.real + p.imag * r.imag) < 0:
                    r = -r
                d[ll] = s / (p + r)
                h = g - d[ll]
                for i in range(l1, n):
                    d[i] -= h
                f += h
                g = d[m]
                if g == 0:
                    g = b
                h = g
                s = 0.0 + 0.0j
                for i in range(m - 1, ll - 1, -1):
                    p = g * h
                    r = p + e[i]
                    e[i + 1] = s * r
                    s = e[i] / r
                    d[i + 1] = h + s * (h + d[i])
                    g = d[i] - e[i] / g
                    if g == 0:
                        g = b
                    h = g * p / r
                e[ll] = s * g
                d[ll] = h
                if h == 0:
                    break
                if abs(e[ll]) <= abs(c / h):
                    break
                e[ll] = h * e[ll]
                if e[ll] == 0:
                    break
        d[ll] = d[ll] + f
    return True

@njit(cache=True)
def weierstrass(dg, e2, re, cx, rw, cw):
    """|W_i| for the real roots ``re`` and the upper-half roots ``cx`` of det(z - tridiag(dg, e2))."""
    n = dg.size
    nr = re.size
    nc = cx.size
    sgn = -1.0 if n % 2 == 1 else 1.0  # q(z) = det(z - T) = (-1)^n det(T - z)
    big = 1e100
    for i in range(nr):
        z = re[i]
        p0 = 1.0
        p1 = dg[0] - z
        den = 1.0
        ex = 0  # the value is (p1 / den) * 1e100**ex
        k = 0  # next real root to divide by
        for r in range(1, n):
            p2 = (dg[r] - z) * p1 - e2[r - 1] * p0
            p0 = p1
            p1 = p2
            if k == i:
                k += 1
            if k < nr:
                den *= z - re[k]
                k += 1
            if abs(p1) > big:
                p1 /= big
                p0 /= big
                ex += 1
            elif abs(p1) < 1.0 / big and abs(p0) < 1.0 / big:
                p1 *= big
                p0 *= big
                ex -= 1
            if abs(den) > big:
                den /= big
                ex -= 1
            elif abs(den) < 1.0 / big:
                den *= big
                ex += 1
        while k < nr:
            if k != i:
                den *= z - re[k]
            k += 1
        for jc in range(nc):
            dz = z - cx[jc]
            den *= dz.real * dz.real + dz.imag * dz.imag
            if abs(den) > big:
                den /= big
                ex -= 1
            elif abs(den) < 1.0 / big:
                den *= big
                ex += 1
        w = sgn * p1 / den
        if ex != 0:
            w = w * 1e100**ex if ex < 3 and ex > -3 else (np.inf if ex > 0 else 0.0)
        rw[i] = abs(w)
    for i in range(nc):
        z = cx[i]
        p0 = 1.0 + 0.0j
        p1 = dg[0] - z
        ex = 0
        for r in range(1, n):
            p2 = (dg[r] - z) * p1 - e2[r - 1] * p0
            p0 = p1
            p1 = p2
            if abs(p1) > big:
                p1 /= big
                p0 /= big
                ex += 1
            elif abs(p1) < 1.0 / big and abs(p0) < 1.0 / big:
                p1 *= big
                p0 *= big
                ex -= 1
        den = z - np.conj(z)
        for k in range(nr):
            den *= z - re[k]
            if abs(den) > big:
                den /= big
                ex -= 1
            elif abs(den) < 1.0 / big:
                den *= big
                ex += 1
        for jc in range(nc):
            if jc != i:
                den *= (z - cx[jc]) * (z - np.conj(cx[jc]))
                if abs(den) > big:
                    den /= big
                    ex -= 1
                elif abs(den) < 1.0 / big:
                    den *= big
                    ex += 1
        w = sgn * p1 / den
        aw = abs(w)
        if ex != 0:
            aw = aw * 1e100**ex if ex < 3 and ex > -3 else (np.inf if ex > 0 else 0.0)
        cw[i] = aw

@njit(cache=True)
def candidate(f, g, kap):
    """R^T G R (pentadiagonal, lower band s[i, k] = S[i, i-k]) and J for F = R J R^T; growth of F's LDL^T."""
    m = f.size
    d, lm, grow = ldl(f, kap)
    s = np.zeros((m, 4))
    sig = np.ones(m)
    if not np.isfinite(grow):
        return s, sig, grow
    r = np.sqrt(np.abs(d))
    mm = lm * r  # R[i + 1, i]
    for i in range(m):
        if d[i] < 0:
            sig[i] = -1.0
    for i in range(m):
        ki = kap[i] if i < m - 1 else 0.0
        gi1 = g[i + 1] if i < m - 1 else 0.0
        s[i, 0] = r[i] * r[i] * g[i] + 2.0 * r[i] * mm[i] * ki + mm[i] * mm[i] * gi1
        if i < m - 1:
            ki1 = kap[i + 1] if i < m - 2 else 0.0
            mi1 = mm[i + 1]
            s[i + 1, 1] = r[i] * r[i + 1] * ki + mm[i] * r[i + 1] * g[i + 1] + mm[i] * mi1 * ki1
        if i < m - 2:
            s[i + 2, 2] = mm[i] * r[i + 2] * kap[i + 1]
    return s, sig, grow

@njit(cache=True)
def candidate_growths(a, b, kap):
    """Element growth of the LDL^T of the four candidates: A, A reversed, B, B reversed (step 1)."""
    out = np.empty(4)
    _, _, out[0] = ldl(a, kap)
    _, _, out[1] = ldl(a[::-1].copy(), kap[::-1].copy())
    _, _, out[2] = ldl(b, kap)
    _, _, out[3] = ldl(b[::-1].copy(), kap[::-1].copy())
    return out


@njit(cache=True)
def sigma_candidate(a, b, kap, pick, max_cond, max_iter):
    """Steps 1-3 with candidate ``pick`` (0: A, 1: A reversed, 2: B, 3: B reversed):
    (code, eigenvalues (complex, M), growth, worst hyperbolic condition, dg, e2)."""
    m = a.size
    z = np.zeros(m, dtype=np.complex128)
    dg = np.zeros(m)
    e2 = np.zeros(max(m - 1, 0))
    if pick == 0:
        s, sig, grow = candidate(a, b, kap)
    elif pick == 1:
        s, sig, grow = candidate(a[::-1].copy(), b[::-1].copy(), kap[::-1].copy())
    elif pick == 2:
        s, sig, grow = candidate(b, a, kap)
    else:
        s, sig, grow = candidate(b[::-1].copy(), a[::-1].copy(), kap[::-1].copy())
    if not np.isfinite(grow):
        return 1, z, grow, 0.0, dg, e2
    worst = reduce_pencil(s, sig, max_cond)
    if not worst <= max_cond:
        return 2, z, grow, worst, dg, e2
    for i in range(m):
        dg[i] = sig[i] * s[i, 0]
    for i in range(m - 1):
        e2[i] = sig[i] * sig[i + 1] * s[i + 1, 1] * s[i + 1, 1]
    for i in range(m):
        z[i] = dg[i]
    if not tqlrat(z, e2, max_iter):
        return 3, z, grow, worst, dg, e2
    return 0, z, grow, worst, dg, e2


@njit(cache=True)
def sigma_kernel(a, b, kap, max_growth, max_cond, max_iter):
    """Steps 1-3 with the candidate of least growth: (code, eigenvalues (complex, M), growth, worst hyperbolic
    condition, dg, e2)."""
    grows = candidate_growths(a, b, kap)
    pick = int(np.argmin(grows))
    if not grows[pick] <= max_growth:
        m = a.size
        return 1, np.zeros(m, dtype=np.complex128), grows[pick], 0.0, np.zeros(m), np.zeros(max(m - 1, 0))
    return sigma_candidate(a, b, kap, pick, max_cond, max_iter)

@njit(cache=True, error_model="numpy")
def _norm(v, e):
    a = abs(v.real) + abs(v.imag)
    if a > 1e150:
        return v * 1e-150, e + 150
    if a < 1e-150 and a > 0:
        return v * 1e150, e - 150
    return v, e

@njit(cache=True, error_model="numpy")
def _scale_den(den, ed):
    """Keep a running product within 1e+-100 (a power-of-ten exponent ``ed`` aside): comparisons, no division."""
    a = abs(den.real) + abs(den.imag)
    if a > 1e100:
        return den * 1e-100, ed + 100
    if a < 1e-100:
        return den * 1e100, ed - 100
    return den, ed


@njit(cache=True, error_model="numpy")
def weierstrass_ba(bands, re, cx, ir, ic, wr, wc):
    """Signed Weierstrass corrections of det(z - B A) (B A from its five diagonals ``bands``) at the real
    roots ``re[ir]`` and the upper-half roots ``cx[ic]`` (their mirrors are roots too), written to ``wr[ir]``,
    ``wc[ic]``. O(M) per root: one banded determinant, then the product of the differences to the other roots
    (multiplied up and divided once; coinciding roots give an infinite correction, reported as 1e300)."""
    m_total = bands.shape[0]
    sgn = -1.0 if m_total % 2 == 1 else 1.0
    w_r = np.zeros((3, 6))
    w_c = np.zeros((3, 6), dtype=np.complex128)
    nr = re.size
    nc = cx.size
    for ii in range(ir.size):
        i = ir[ii]
        x = re[i]
        m, e = det_band(bands, x, w_r)
        m = m * sgn
        den = 1.0
        ed = 0
        for j in range(nr):
            if j != i:
                den *= x - re[j]
                den, ed = _scale_den(den, ed)
        for j in range(nc):
            d = x - cx[j]
            den *= d.real * d.real + d.imag * d.imag
            den, ed = _scale_den(den, ed)
        m, e = _norm(m / den, e - ed)
        wv = m * 10.0 ** e if e > -300 else 0.0
        if e > 300 or not np.isfinite(wv):
            wv = 1e300
        wr[i] = wv
    for ii in range(ic.size):
        i = ic[ii]
        z = cx[i]
        m, e = det_band(bands, z, w_c)
        m = m * sgn
        den = z - np.conj(z)
        ed = 0
        for j in range(nr):
            den *= z - re[j]
            den, ed = _scale_den(den, ed)
        for j in range(nc):
            if j != i:
                den *= (z - cx[j]) * (z - np.conj(cx[j]))
                den, ed = _scale_den(den, ed)
        m, e = _norm(m / den, e - ed)
        wv = m * 10.0 ** e if e > -300 else 0.0j
        if e > 300 or not (np.isfinite(wv.real) and np.isfinite(wv.imag)):
            wv = 1e300 + 0j
        wc[i] = wv


def _kernel():
    """The compiled kernels (numba's disk cache makes this cheap after the first process)."""
    return sigma_kernel, weierstrass, weierstrass_ba


def _lambda_bound(z: np.ndarray, r: np.ndarray, gamma: float) -> np.ndarray:
    """Upper bound of Re lambda = -Gamma + |Re sqrt(Gamma^2 - sigma)| over the disk |sigma - z| <= r.

    With w = Gamma^2 - z and w' in the disk: ||Re sqrt w| - |Re sqrt w'|| <= |sqrt w -+ sqrt w'| (a sign chosen
    to make the sum |sqrt w +- sqrt w'| >= sqrt|w|), so the change is at most min(r / sqrt|w|,
    sqrt|w| + sqrt(|w| + r)).
    """
    w = gamma * gamma - z
    aw = np.abs(w)
    with np.errstate(divide="ignore", invalid="ignore"):
        d = np.minimum(np.where(aw > 0, r / np.sqrt(aw), np.inf), np.sqrt(aw) + np.sqrt(aw + r))
    return -gamma + np.abs(np.sqrt(w.astype(complex)).real) + d


def _bounds(re, cx, rr, rc, gamma):
    """Upper bounds of Re lambda per root disk; a real root whose disk meets no other disk holds exactly one
    eigenvalue, which is real (the spectrum is conjugate-symmetric): its bound is on the interval only."""
    ub_c = _lambda_bound(cx, rc, gamma)
    ub_r = _lambda_bound(re.astype(complex), rr, gamma)
    iso = np.ones(re.size, dtype=bool)
    if re.size > 1:
        gap = np.diff(re) > rr[:-1] + rr[1:]
        iso[:-1] &= gap
        iso[1:] &= gap
    if cx.size:
        near = cx.imag <= rc  # complex disks reaching the real axis: the real disks they meet are not isolated
        for j in np.flatnonzero(near):
            iso &= np.abs(re - cx[j].real) > rr + rc[j]
    w = gamma * gamma - (re - rr)  # the smallest sigma of the interval gives the largest Re lambda
    ub_r = np.where(iso, -gamma + np.sqrt(np.maximum(w, 0.0)), ub_r)
    return ub_r, ub_c, iso


def _pair(z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Split QL eigenvalues into real roots and upper-half roots of a conjugate-symmetric set of the same size.

    |Im z| <= PAIR_TOL * scale: real. The others are matched greedily, each upper one with the nearest mirror
    of a lower one; a value left without a partner becomes a real root (its real part). The types are only
    starting values: the certificate decides.
    """
    scale = max(1.0, float(np.abs(z).max()))
    real = np.abs(z.imag) <= PAIR_TOL * scale
    up = z[~real & (z.imag > 0)]
    down = np.conj(z[~real & (z.imag < 0)])
    reals = [z.real[real]]
    pairs = []
    if up.size and up.size == down.size:  # the usual case: each upper value's partner is its mirror in order
        up_s = up[np.argsort(up.real, kind="stable")]
        down_s = down[np.argsort(down.real, kind="stable")]
        dist = np.abs(up_s - down_s)
        if dist.max() <= 1e-4 * scale:
            re = np.sort(z.real[real])
            cx = 0.5 * (up_s + down_s)
            return re, cx[np.argsort(cx.real)]
    if up.size and down.size:
        dist = np.abs(up[:, None] - down[None, :])
        used_u = np.zeros(up.size, dtype=bool)
        used_d = np.zeros(down.size, dtype=bool)
        for flat in np.argsort(dist, axis=None):
            iu, idn = divmod(int(flat), down.size)
            if used_u[iu] or used_d[idn]:
                continue
            if dist[iu, idn] > 1e-4 * scale:
                break
            used_u[iu] = used_d[idn] = True
            pairs.append(0.5 * (up[iu] + down[idn]))
        reals += [up.real[~used_u], down.real[~used_d]]
    else:
        reals += [up.real, down.real]
    re = np.sort(np.concatenate(reals))
    cx = np.asarray(pairs, dtype=complex)
    return re, cx[np.argsort(cx.real)] if cx.size else cx


def certified_sigma(a_diag: np.ndarray, b_diag: np.ndarray, kappa: np.ndarray, bands: np.ndarray, gamma: float,
                    tol: float = LAMBDA_TOL, exact_zero: bool = False):
    """All eigenvalues of B A with max Re lambda certified to ``tol`` (lambda = -Gamma + sqrt(Gamma^2 - sigma)).

    Steps 1-3 of the module docstring give approximations with their types; then the Weierstrass corrections
    W_i of det(z - B A) itself (``bands``: its five diagonals) give inclusion disks |z - z_i| <= M |W_i| that
    hold every eigenvalue of B A. Roots whose disk could lift max Re lambda by more than ``tol`` (or make the
    leading eigenvalue's type uncertain) are polished by Weierstrass steps z_i <- z_i - W_i (the other roots'
    corrections are updated exactly in O(M) per moved root), at most ``MAX_POLISH`` rounds. Returns
    ``(sigma, info)``; ``sigma`` is None when the point is not certified (``info["reason"]`` says why): the
    caller computes it densely. ``exact_zero``: 0 is known to be an eigenvalue (A phi = 0, the phase mode):
    the real root whose disk holds 0 and no other disk is set to 0 exactly (round-off would otherwise leave
    Re lambda = sqrt(|sigma|) ~ 1e-7 uncertain in the conservative case).
    """
    STATS["points"] += 1
    a_diag = np.ascontiguousarray(a_diag, dtype=float)
    b_diag = np.ascontiguousarray(b_diag, dtype=float)
    kappa = np.ascontiguousarray(kappa, dtype=float)
    grows = candidate_growths(a_diag, b_diag, kappa)
    order = [int(c) for c in np.argsort(grows, kind="stable") if grows[c] <= MAX_GROWTH][:MAX_CANDIDATES]
    info = {"growth": float(grows.min()), "hyperbolic_cond": np.nan, "polished": 0, "rounds": 0, "candidates": 0,
            "reason": "growth"}
    for pick in order:
        code, z, grow, worst, _, _ = sigma_candidate(a_diag, b_diag, kappa, pick, MAX_HYPERBOLIC_COND, MAX_QL_ITER)
        info.update(growth=float(grow), hyperbolic_cond=float(worst), candidate=pick)
        info["candidates"] += 1
        if code != OK:
            info["reason"] = FAIL_REASONS[code]
            continue
        sigma = _certify(z, bands, gamma, tol, exact_zero, info)
        if sigma is not None:
            info.pop("reason", None)
            return sigma, info
        if info["reason"] == "hopeless":  # then the others were too wherever measured (c1 = 0.95, 400 cells)
            break
    return None, info


def _certify(z, bands, gamma, tol, exact_zero, info, *, roots=None, warm=False):
    """Step 4 on the approximations ``z`` of one candidate: the certified eigenvalues, or None (``info["reason"]``).

    A candidate whose first inclusion disks leave more than ``HOPELESS`` of the roots open (its reduction lost
    the spectrum, as on the narrow-gap lines c1 = 0.95, where every candidate's eigenvalues are off by about
    0.05) is given up at once: polishing from there (Durand-Kerner steps) did not converge on any such point,
    and the point goes to the dense fallback without trying the other candidates (where one candidate was
    hopeless, all four were; the retries that certify follow a refused pairing or radius, after polishing).

    ``roots``: (real roots, upper-half roots) to start from instead of pairing ``z`` (a warm start). ``warm``: no
    hopeless exit, ``WARM_POLISH`` rounds, and every full Weierstrass step damped to ``WARM_DAMP`` times the
    distance of a root to its nearest neighbour (a start off by more than the spacing otherwise throws roots far
    out). The certificate itself is the same: the starting values never enter the bound.
    """
    m = bands.shape[0]
    re, cx = _pair(z) if roots is None else (np.sort(np.asarray(roots[0], dtype=float)),
                                             np.asarray(roots[1], dtype=complex).copy())
    max_polish = WARM_POLISH if warm else MAX_POLISH
    wr = np.zeros(re.size)
    wc = np.zeros(cx.size, dtype=complex)
    weierstrass_ba(bands, re, cx, np.arange(re.size), np.arange(cx.size), wr, wc)
    # coinciding or overflowing roots give inf/nan corrections: the finite checks below turn them into a
    # dense fallback (reason "radius"), so numpy's warnings about them are not needed
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        for rnd in range(max_polish + 1):
            rr = m * np.abs(wr)
            rc = m * np.abs(wc)
            if not (np.all(np.isfinite(rr)) and np.all(np.isfinite(rc))):
                info["reason"] = "radius"
                return None
            ub_r, ub_c, iso = _bounds(re, cx, rr, rc, gamma)
            if exact_zero and re.size:
                k0 = int(np.argmin(np.abs(re)))
                if iso[k0] and abs(re[k0]) <= rr[k0]:
                    re[k0] = 0.0
                    ub_r[k0] = 0.0
            lam_r = -gamma + np.sqrt(np.maximum(gamma * gamma - re, 0.0))
            lam_c = -gamma + np.abs(np.sqrt(gamma * gamma - cx).real)
            top = max(lam_r.max(initial=-np.inf), lam_c.max(initial=-np.inf))
            bad_r = ub_r > top + tol
            bad_c = ub_c > top + tol
            # the leading eigenvalue's type: its disk must hold exactly one eigenvalue of that type
            lead_c = lam_c.max(initial=-np.inf) >= lam_r.max(initial=-np.inf)
            if lead_c and cx.size:
                k = int(np.argmax(lam_c))
                dist_r = np.abs(re - cx[k]) if re.size else np.zeros(0)
                alone = cx[k].imag > rc[k] and np.all(dist_r > rr + rc[k])
                others = np.abs(cx - cx[k]) > rc + rc[k]
                others[k] = True
                alone = alone and bool(np.all(others)) and bool(np.all(np.abs(cx - np.conj(cx[k])) > rc + rc[k]))
                if not alone:
                    bad_c[k] = True
            elif re.size:
                k = int(np.argmax(lam_r))
                if not iso[k]:
                    bad_r[k] = True
            if not bad_r.any() and not bad_c.any():
                info["rounds"] = rnd
                return np.concatenate([re, cx, np.conj(cx)])
            if rnd == 0 and not warm and bad_r.sum() + bad_c.sum() > HOPELESS * m:
                info["reason"] = "hopeless"
                return None
            if warm and rnd >= WARM_STALL and bad_r.sum() + bad_c.sum() > MAX_POLISHED:
                info["reason"] = "radius"  # still many roots open: a start that does not converge (costly to keep)
                return None
            if rnd == max_polish:
                break
            ir = np.flatnonzero(bad_r)
            ic = np.flatnonzero(bad_c)
            info["polished"] += ir.size + ic.size
            if ir.size + ic.size > MAX_POLISHED:  # a full Jacobi step is cheaper than the updates
                if warm:
                    wr, wc = _damped(re, cx, wr, wc)
                re = re - wr
                cx = cx - wc
                crossed = np.flatnonzero(cx.imag <= 0)
                if crossed.size:  # a pair that steps onto the real axis: two real roots from now on
                    re, cx = _retype(re, cx, crossed)
                    info["retyped"] = info.get("retyped", 0) + crossed.size
                    wr, wc = np.zeros(re.size), np.zeros(cx.size, dtype=complex)
                weierstrass_ba(bands, re, cx, np.arange(re.size), np.arange(cx.size), wr, wc)
                continue
            crossed = np.flatnonzero((cx - wc).imag <= 0)
            crossed = crossed[np.isin(crossed, ic)]
            if crossed.size:  # re-typed as two real roots, then every correction recomputed (O(M^2), rare)
                cx = cx.copy()
                cx[crossed] = cx[crossed] - wc[crossed]
                re, cx = _retype(re, cx, crossed)
                info["retyped"] = info.get("retyped", 0) + crossed.size
                wr, wc = np.zeros(re.size), np.zeros(cx.size, dtype=complex)
                weierstrass_ba(bands, re, cx, np.arange(re.size), np.arange(cx.size), wr, wc)
                continue
            for i in ir:
                old = re[i]
                new = old - wr[i]
                f = (re - old) / (re - new)
                f[i] = 1.0
                wr *= f
                wc *= (cx - old) / (cx - new)
                re[i] = new
            for i in ic:
                old = cx[i]
                new = old - wc[i]
                if new.imag <= 0:
                    info["reason"] = "pairing"
                    return None
                wr *= np.abs(re - old) ** 2 / np.abs(re - new) ** 2
                f = (cx - old) * (cx - np.conj(old)) / ((cx - new) * (cx - np.conj(new)))
                f[i] = 1.0
                wc *= f
                cx[i] = new
            weierstrass_ba(bands, re, cx, ir, ic, wr, wc)
    info["reason"] = "radius"
    return None


def _damped(re, cx, wr, wc):
    """Weierstrass steps shortened to ``WARM_DAMP`` times each root's distance to its nearest neighbour (the
    conjugates included) and to 1e-3 of the spectral scale; non-finite steps become 0 (the root stays)."""
    allz = np.concatenate([re.astype(complex), cx, np.conj(cx)])
    if allz.size < 2:
        return wr, wc
    order = np.argsort(allz.real)
    near = np.full(allz.size, np.inf)
    zs = allz[order]
    for lag in range(1, 9):  # neighbours by real part: enough for the nearest one in these spectra, O(M)
        d = np.abs(zs[lag:] - zs[:-lag])
        near[order[lag:]] = np.minimum(near[order[lag:]], d)
        near[order[:-lag]] = np.minimum(near[order[:-lag]], d)
    scale = max(1.0, float(np.abs(allz).max()))
    cap = np.minimum(WARM_DAMP * near, 1e-3 * scale)
    wr = np.where(np.isfinite(wr), wr, 0.0)
    wc = np.where(np.isfinite(wc), wc, 0.0)
    fr = np.minimum(1.0, cap[:re.size] / np.maximum(np.abs(wr), 1e-300))
    fc = np.minimum(1.0, cap[re.size:re.size + cx.size] / np.maximum(np.abs(wc), 1e-300))
    return wr * fr, wc * fc


def predict_roots(history, nu: float):
    """Starting roots at ``nu`` from the full spectra of the line's last two points ``history`` =
    [(nu0, re0, cx0), (nu1, re1, cx1)]: the real roots and the upper-half roots of the two points are matched by an
    optimal assignment (``scipy.optimize.linear_sum_assignment`` on the distances; the counts may differ, unmatched
    roots of the last point stay where they are) and extrapolated linearly in nu; a complex root that the
    extrapolation pushes below the real axis keeps its last imaginary part. Returns (real roots, upper-half roots)
    with the types of the last point (the certificate's polish re-types pairs that land on the axis)."""
    from scipy.optimize import linear_sum_assignment

    (nu0, r0, c0), (nu1, r1, c1) = history[-2], history[-1]
    t = (nu - nu1) / (nu1 - nu0) if nu1 != nu0 else 0.0

    def extrap(z0, z1):
        out = z1.copy()
        if z0.size and z1.size:
            i0, i1 = linear_sum_assignment(np.abs(z0[:, None] - z1[None, :]))
            out[i1] = z1[i1] + t * (z1[i1] - z0[i0])
        return out

    re = np.sort(extrap(r0.astype(complex), r1.astype(complex)).real)
    cx = extrap(c0, c1)
    cx = np.where(cx.imag > 0, cx, cx.real + 1j * np.abs(c1.imag))
    return re, cx


def warm_sigma(bands: np.ndarray, gamma: float, roots, tol: float = LAMBDA_TOL, exact_zero: bool = False):
    """All eigenvalues of B A with max Re lambda certified to ``tol``, from the starting roots ``roots`` =
    (real roots, upper-half roots) instead of a reduction: ``(sigma, info)``, ``sigma`` None when refused. The
    certificate is that of :func:`certified_sigma` (the disks of det(z - B A)), so a wrong start is refused, never
    accepted; it must hold M roots in all (reals + 2 x pairs), else it is refused at once (reason "count")."""
    info = {"polished": 0, "rounds": 0, "reason": "count"}
    re, cx = roots
    if re.size + 2 * cx.size != bands.shape[0]:
        return None, info
    sigma = _certify(None, bands, gamma, tol, exact_zero, info, roots=(re, cx), warm=True)
    if sigma is not None:
        info.pop("reason", None)
    return sigma, info


def _retype(re: np.ndarray, cx: np.ndarray, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The complex roots ``cx[idx]`` (upper half plane, one per conjugate pair) replaced by two real roots each,
    Re z -+ |Im z| (a pair that the iteration pushes onto the real axis splits into two real eigenvalues there);
    the inclusion test afterwards decides, as for every other root."""
    z = cx[idx]
    d = np.maximum(np.abs(z.imag), 1e-300)
    extra = np.concatenate([z.real - d, z.real + d])
    return np.concatenate([re, extra]), np.delete(cx, idx)


class HopelessStreak:
    """The run of consecutive hopeless points on one omega line (in the order the line is computed).

    :meth:`attempt` says whether the next point should try the O(M^2) path at all (see ``HOPELESS_STREAK``);
    :meth:`record` takes the outcome of a point (``None`` for a skipped one, which continues the streak).
    """

    def __init__(self):
        self.streak = 0
        self.history: list = []  # (nu, real roots, upper-half roots) of the line's last two points (warm starts)
        self.warm_fail = 0  # refused warm starts in a row

    def attempt(self) -> bool:
        if self.streak < HOPELESS_STREAK:
            return True
        return (self.streak - HOPELESS_STREAK) % HOPELESS_RETRY == HOPELESS_RETRY - 1

    def attempt_warm(self) -> bool:
        """A warm start is possible (two previous spectra) and not deep in a run of refused ones."""
        if len(self.history) < 2:
            return False
        if self.warm_fail < WARM_FAIL_STREAK:
            return True
        return (self.warm_fail - WARM_FAIL_STREAK) % HOPELESS_RETRY == HOPELESS_RETRY - 1

    def push(self, nu: float | None, sigma: np.ndarray | None) -> None:
        """Keep the full spectrum of the point just computed (certified or dense) as a start for the next ones."""
        if nu is None or sigma is None:
            self.history = []
            return
        sigma = np.asarray(sigma, dtype=complex)
        scale = max(1.0, float(np.abs(sigma).max(initial=0.0)))
        real = np.abs(sigma.imag) <= PAIR_TOL * scale
        up = sigma[~real & (sigma.imag > 0)]
        self.history = [*self.history[-1:], (float(nu), np.sort(sigma.real[real]), up[np.argsort(up.real)])]

    def record(self, info: dict | None) -> None:
        if info is None or info.get("reason") == "hopeless":
            self.streak += 1
        else:
            self.streak = 0


def line_sigma(a_diag, b_diag, kappa, bands, gamma, *, exact_zero: bool, streak: HopelessStreak | None,
               nu: float | None = None, dense=None, warm: bool | None = None):
    """:func:`certified_sigma` for a point of an omega line, or None where the caller must use the dense path.

    ``streak`` (the line's :class:`HopelessStreak`, or None for a point alone) skips the attempt deep in a run of
    hopeless points; a skipped point counts as a point, a fallback and ``skipped`` in :data:`STATS`, a refused one
    as a fallback with its reason. ``warm`` (default :data:`WARM_START`), with ``nu`` and a ``streak``: a point
    that is hopeless or skipped is first tried from the roots predicted from the line's previous spectra
    (:func:`predict_roots`, :func:`warm_sigma`); certified so, it counts as ``warm`` and not as a fallback.
    ``dense``: a callable computing the point's eigenvalues by the reference path; with it, a refused point is
    computed here (and its spectrum kept for the next warm start) and the result is never None."""
    warm = WARM_START if warm is None else warm
    if streak is None or streak.attempt():
        sigma, info = certified_sigma(a_diag, b_diag, kappa, bands, gamma, exact_zero=exact_zero)
    else:
        sigma, info = None, None
        STATS["points"] += 1
    if streak is not None:
        streak.record(info)
    if sigma is None and warm and streak is not None and nu is not None and (info is None or info.get("reason")
                                                                           == "hopeless") and streak.attempt_warm():
        sigma, winfo = warm_sigma(bands, gamma, predict_roots(streak.history, nu), exact_zero=exact_zero)
        if sigma is not None:
            STATS["warm"] += 1
            streak.warm_fail = 0
        else:
            STATS["warm_refused"] += 1
            streak.warm_fail += 1
    elif sigma is None and streak is not None and streak.warm_fail >= WARM_FAIL_STREAK:
        streak.warm_fail += 1  # a point skipped by the warm gate continues its run
    if sigma is None:
        if info is None:
            STATS["fallback"] += 1
            STATS["skipped"] += 1
        else:
            _fail(info)
        if dense is not None:
            sigma = dense()
    if streak is not None:
        streak.push(nu, sigma)
    return sigma


def _fail(info: dict) -> None:
    STATS["fallback"] += 1
    STATS[info["reason"]] = STATS.get(info["reason"], 0) + 1


def _traces(bands: np.ndarray) -> tuple[float, float]:
    """trace(B A) and trace((B A)^2) from the five diagonals (``workers.spectrum_structured.ba_bands``)."""
    t1 = float(bands[:, 2].sum())
    # trace(X^2) = sum_ij X_ij X_ji: the diagonal, and the pairs (r, r+1), (r, r+2)
    t2 = float((bands[:, 2] ** 2).sum() + 2 * (bands[:-1, 3] * bands[1:, 1]).sum()
               + 2 * (bands[:-2, 4] * bands[2:, 0]).sum())
    return t1, t2


def tridiagonal_sigma(a_diag: np.ndarray, b_diag: np.ndarray, kappa: np.ndarray, bands: np.ndarray):
    """All eigenvalues of B A, A = K + diag(a_diag), B = K + diag(b_diag), K with off-diagonal ``kappa``.

    ``bands``: the five diagonals of B A (for the trace identities). Returns ``(sigma, radius, code, info)``:
    ``sigma`` the M eigenvalues (reals, then the upper-half ones, then their conjugates), ``radius`` the
    Weierstrass inclusion radii M |W_i| in the same order, ``code`` 0 or a key of :data:`FAIL_REASONS`
    (then ``sigma`` is None), ``info`` a dict (growth, worst hyperbolic condition, trace residuals).
    """
    sigma_kernel, weierstrass, _ = _kernel()
    m = a_diag.size
    code, z, grow, worst, dg, e2 = sigma_kernel(np.ascontiguousarray(a_diag, dtype=float),
                                                np.ascontiguousarray(b_diag, dtype=float),
                                                np.ascontiguousarray(kappa, dtype=float),
                                                MAX_GROWTH, MAX_HYPERBOLIC_COND, MAX_QL_ITER)
    info = {"growth": float(grow), "hyperbolic_cond": float(worst)}
    if code != OK:
        return None, None, code, info
    scale = max(1.0, float(np.abs(z).max()))
    # pair into reals and conjugate pairs
    tiny = 1e-10 * scale
    real = np.abs(z.imag) <= tiny
    re = np.sort(z.real[real])
    up = z[~real & (z.imag > 0)]
    down = z[~real & (z.imag < 0)]
    if up.size != down.size:
        return None, None, FAIL_PAIRING, info
    up = up[np.argsort(up.real)]
    down = down[np.argsort(down.real)]
    if up.size and np.max(np.abs(up - np.conj(down))) > 1e-6 * scale:
        return None, None, FAIL_PAIRING, info
    up = 0.5 * (up + np.conj(down))
    sigma = np.concatenate([re, up, np.conj(up)])
    t1, t2 = _traces(bands)
    r1 = abs(float(sigma.real.sum()) - t1)
    r2 = abs(float((sigma * sigma).real.sum()) - t2)
    info.update(trace=r1, trace2=r2)
    if r1 > TRACE_RTOL * m * scale or r2 > TRACE_RTOL * m * scale * scale:
        return None, None, FAIL_TRACE, info
    rw = np.empty(re.size)
    cw = np.empty(up.size)
    weierstrass(dg, e2, re, up, rw, cw)
    radius = m * np.concatenate([rw, cw, cw])
    return sigma, radius, OK, info
