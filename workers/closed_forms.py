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
