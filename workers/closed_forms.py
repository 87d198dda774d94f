"""Closed-form results: linear spectra, onset, the phase-locking rotation, the paper's approximation.

Everything here is exact except the functions whose names start with ``paper_``: those implement the
paper's analytic approximation (eq:Ls_final ... eq:power_edge_approx) as written, because the
paper's figures draw it. PHYSICS.md section 4 records where it is not exact (its onset slope).
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "chi",
    "nu_of_omega",
    "omega_of_nu",
    "onset_omega",
    "zeta",
    "essential_spectrum",
    "band_edges",
    "edge_eigenvalues_zero",
    "onset_slope",
    "onset_profile",
    "open_edge_splitting",
    "open_edge_right_share",
    "paper_decay_factor",
    "paper_tau",
    "paper_zeta",
    "paper_power",
    "paper_profile",
]


def chi(h: float, gamma: float) -> float:
    """chi = sqrt(h^2 - Gamma^2); NaN when |h| < Gamma (no phase-locked state)."""
    d = h * h - gamma * gamma
    return float(np.sqrt(d)) if d >= 0 else float("nan")


def nu_of_omega(omega, h: float, gamma: float, branch: int):
    """nu_s = omega - s chi (eq:nu_s_def)."""
    return np.asarray(omega, dtype=float) - branch * chi(h, gamma)


def omega_of_nu(nu, h: float, gamma: float, branch: int):
    return np.asarray(nu, dtype=float) + branch * chi(h, gamma)


def onset_omega(h: float, gamma: float, branch: int) -> float:
    """Onset of branch s at nu_s = 0, i.e. omega = s chi (eq:omega_c_numerics)."""
    return branch * chi(h, gamma)


def zeta(h: float, gamma: float, branch: int) -> complex:
    """The unit phase zeta_s with conj(zeta_s)^2 = (s chi + i Gamma) / h (PHYSICS.md section 2).

    psi = zeta_s phi with phi real solves the driven-damped stationary problem whenever phi solves
    K phi + phi^3 - nu_s phi = 0. Conservative case (h = Gamma = 0): zeta = 1.
    """
    if h == 0.0:
        if gamma != 0.0:
            raise ValueError("no phase-locked state for h = 0 with Gamma > 0")
        return 1.0 + 0.0j
    c = chi(h, gamma)
    w = (branch * c + 1j * gamma) / h  # = conj(zeta)^2, |w| = 1
    zc = np.sqrt(w)
    return complex(np.conj(zc))


def band_edges(c1: float, c2: float) -> tuple[float, float]:
    """|C(k)| ranges over [|c2 - c1|, c2 + c1] (eq:Ck_def)."""
    return abs(c2 - c1), c1 + c2


def essential_spectrum(omega: float, c1: float, c2: float, h: float, gamma: float, k=None) -> np.ndarray:
    """The four bulk dispersion branches lambda_{sigma,eta}(k) (eq:bulk_dispersion, eq:essential_spectrum).

    Returns a complex array of shape (4, len(k)) over k in [-pi, pi].
    """
    if k is None:
        k = np.linspace(-np.pi, np.pi, 401)
    ck = np.abs(c1 + c2 * np.exp(1j * np.asarray(k)))
    out = []
    for eta in (1, -1):
        root = np.sqrt((h * h - (omega - eta * ck) ** 2).astype(complex))
        out.extend([-gamma + root, -gamma - root])
    return np.array(out)


def edge_eigenvalues_zero(omega: float, h: float, gamma: float) -> np.ndarray:
    """lambda_edge = -Gamma +- sqrt(h^2 - omega^2) (eq:edge_eigs_zero)."""
    root = np.sqrt(complex(h * h - omega * omega))
    return np.array([-gamma + root, -gamma - root])


def onset_slope(c1: float, c2: float) -> float:
    """Exact dP/dnu at nu -> 0+: (c1^2 + c2^2) / (c2^2 - c1^2) (PHYSICS.md section 4)."""
    return (c1 * c1 + c2 * c2) / (c2 * c2 - c1 * c1)


def onset_profile(nu: float, sites: int, c1: float, c2: float) -> np.ndarray:
    """Weakly nonlinear edge state phi_{2n-1} = sqrt(nu (1 + rho^2)) rho^(n-1), phi_{2n} = 0, rho = -c1/c2.

    The projection of the stationary equation onto the linear edge mode (PHYSICS.md sections 4, 7).
    """
    rho = -c1 / c2
    phi = np.zeros(sites)
    n = np.arange((sites + 1) // 2)
    phi[0::2] = np.sqrt(max(nu, 0.0) * (1 + rho * rho)) * rho**n
    return phi


# --------------------------------------------------------------------------- the open chain (2N sites)
def open_edge_splitting(c1: float, c2: float, cells: int) -> float:
    """Splitting delta of the two edge modes of the open chain of 2N sites: K has eigenvalues +-delta.

    With intra-cell bond c1 and inter-cell bond c2, the edge pair has Bloch number k = pi + i kappa, where
    kappa > 0 solves c1 sinh((N + 1) kappa) = c2 sinh(N kappa) (the quantization of a_{N+1} = 0 for the
    chain b_0 = 0, ..., b_N). Rewritten as c2 - c1 e^kappa = e^(-2 N kappa) (c2 - c1 e^-kappa), the energy
    E^2 = (c2 - c1 e^kappa)(c2 - c1 e^-kappa) gives, without cancellation,

        delta = e^(-N kappa) (c2 - c1 e^(-kappa))  ~  (c2^2 - c1^2) / c2 * (c1 / c2)^N   (PHYSICS.md section 7).

    The root exists for N (c2 - c1) > c1; for shorter chains (or c1 >= c2) there is no separated edge pair
    and the smallest |eigenvalue| of K is returned (computed, not closed form).
    """
    c1, c2, n = float(c1), float(c2), int(cells)
    if not (0.0 < c1 and n * (c2 - c1) > c1):
        from scipy.linalg import eigvalsh_tridiagonal

        kappa = np.where(np.arange(2 * n - 1) % 2 == 0, c1, c2)
        return float(np.min(np.abs(eigvalsh_tridiagonal(np.zeros(2 * n), kappa))))

    def g(k):
        return c2 - c1 * np.exp(k) - np.exp(-2 * n * k) * (c2 - c1 * np.exp(-k))

    hi = float(np.log(c2 / c1))  # g(hi) < 0; g > 0 just above 0 (the trivial root k = 0)
    lo = 0.5 * hi
    while g(lo) <= 0.0:
        lo *= 0.5
    for _ in range(200):  # bisection to the last bit of kappa (delta's relative error is then ~ N eps)
        mid = 0.5 * (lo + hi)
        if mid in (lo, hi):
            break
        lo, hi = (mid, hi) if g(mid) > 0.0 else (lo, mid)
    k = 0.5 * (lo + hi)
    return float(np.exp(-n * k) * (c2 - c1 * np.exp(-k)))


def open_edge_right_share(nu, delta: float):
    """Fraction of the left-edge state's power on the far (right) edge mode, in the two-mode (dimer) model.

    Projecting the stationary equation onto the two edge modes, coupled by the splitting delta, gives
    A B = delta / g and A^2 + B^2 = nu / g for the left (A) and right (B) amplitudes of the asymmetric
    state. It exists only for nu >= 2 delta (a pitchfork off the two-edge state) and carries the share
    B^2 / (A^2 + B^2) = (1 - sqrt(1 - 4 delta^2 / nu^2)) / 2 ~ (delta / nu)^2 on the right edge.
    NaN below 2 delta, where no left-edge state exists.
    """
    nu = np.asarray(nu, dtype=float)
    with np.errstate(invalid="ignore", divide="ignore"):
        r = 1.0 - 4.0 * (delta / nu) ** 2
        return np.where(r >= 0, 0.5 * (1.0 - np.sqrt(np.where(r >= 0, r, 0.0))), np.nan)


# --------------------------------------------------------------------------- the paper's approximation
def paper_decay_factor(nu, c1: float, c2: float):
    """L_s of eq:Ls_final (the root with 0 < L_s < 1); NaN where the approximation has no such root."""
    nu = np.asarray(nu, dtype=float)
    b = c1 * c1 + c2 * c2 - nu * nu
    disc = nu**4 - 2 * nu * nu * (c1 * c1 + c2 * c2) + (c1 * c1 - c2 * c2) ** 2
    with np.errstate(invalid="ignore"):
        ls = (b - np.sqrt(disc)) / (2 * c1 * c2)
    valid = (disc >= 0) & (ls > 0) & (ls < 1) & (nu > 0) & (np.abs(nu) < abs(c2 - c1))
    return np.where(valid, ls, np.nan)


def paper_tau(h: float, gamma: float, branch: int) -> float:
    """tau_s = (-h + s sqrt(h^2 - Gamma^2)) / Gamma (eq:tau_s); for Gamma = 0 the phase is real."""
    if gamma == 0.0:
        return 0.0
    return (-h + branch * chi(h, gamma)) / gamma


def paper_zeta(h: float, gamma: float, branch: int) -> complex:
    """zeta_s = (1 + i tau_s) / sqrt(1 + tau_s^2) (eq:zeta_s).

    At Gamma = 0 the formula is 0/0; its limit is 1 when s h > 0 and i when s h < 0 (tau -> infinity).
    """
    if gamma == 0.0:
        return 1.0 + 0j if branch * h >= 0 else 1j
    t = paper_tau(h, gamma, branch)
    return complex((1 + 1j * t) / np.sqrt(1 + t * t))


def paper_power(nu, c1: float, c2: float):
    """The paper's approximate power (eq:power_edge_approx) with |A|^2 = nu, |B| = q(L_s)/sqrt(nu).

    NaN outside the approximation's validity (nu <= 0, no root 0 < L_s < 1, |nu| >= |c2 - c1|).
    Near onset it sits below the exact branch by the factor 1 / (1 + rho^2) (PHYSICS.md section 4).
    """
    nu = np.asarray(nu, dtype=float)
    ls = paper_decay_factor(nu, c1, c2)
    with np.errstate(invalid="ignore", divide="ignore"):
        q = c2 - c1 / ls
        a2 = nu
        b2 = q * q / nu
        p = (a2 + b2 * ls * ls) / (1 - ls * ls)
    return np.where(np.isfinite(ls), p, np.nan)


def paper_profile(nu: float, sites: int, c1: float, c2: float, h: float, gamma: float, branch: int) -> np.ndarray:
    """The paper's approximate edge soliton, eq:An_edge_final and eq:Bn_edge_final (complex, M sites)."""
    ls = float(paper_decay_factor(nu, c1, c2))
    z = paper_zeta(h, gamma, branch)
    psi = np.zeros(sites, dtype=complex)
    if not np.isfinite(ls):
        return psi * np.nan
    n_a = np.arange((sites + 1) // 2)
    psi[0::2] = np.sqrt(nu) * z * (-ls) ** n_a
    n_b = np.arange(1, sites // 2 + 1)
    psi[1::2] = (c2 - c1 / ls) / np.sqrt(nu) * z * (-ls) ** n_b
    return psi
