"""The finite SSH lattice: couplings, boundaries, residuals, banded Jacobians, linearization.

Sites j = 0..M-1 (0-based here; the paper counts from 1), a_n = psi_{2n-1}, b_n = psi_{2n}.
The bond between sites j and j+1 has coupling ``kappa[j]``: c1 inside a cell (a_n - b_n),
c2 between cells (b_n - a_{n+1}).

Boundaries
----------
``"paper"``  (eq:numerical_bc, b_0 = b_N = 0): M = 2N - 1 sites a_1, b_1, ..., b_{N-1}, a_N;
             first bond c1, last bond c2. One topological (left) edge when c1 < c2.
``"open"``   the plain open chain of 2N sites; first and last bonds c1, so both ends are topological: an
             edge mode at each end, split by delta (``closed_forms.open_edge_splitting``), and the chain is
             mirror symmetric (site j <-> 2N - 1 - j here). docs/open_chain.md says what the atlas computes on it.

Two stationary problems live here (PHYSICS.md sections 1 and 2):

* the **general path**: F(psi) = K psi + |psi|^2 psi - (omega + i Gamma) psi + h conj(psi) = 0
  (eq:stationary_system) on 2M real unknowns, Re/Im interleaved (u_0, v_0, u_1, v_1, ...), whose
  Jacobian J_F is block tridiagonal (banded with 2 sub- and 2 super-diagonals), and the
  linearization L = S J_F (eq:linear_stability_problem);
* the **phase-locked path**: G(phi) = K phi + phi^3 - nu phi = 0 on M real unknowns, tridiagonal.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = [
    "BOUNDARIES",
    "Lattice",
    "make_lattice",
    "general_residual",
    "general_jacobian_banded",
    "general_jacobian_dense",
    "linearization_dense",
    "linearization_banded",
    "phase_locked_residual",
    "phase_locked_jacobian_banded",
    "banded_to_dense",
    "dense_to_banded",
]

BOUNDARIES = ("paper", "open")


@dataclass(frozen=True)
class Lattice:
    """A finite SSH chain: ``sites`` sites and the ``kappa`` of each of its ``sites - 1`` bonds."""

    cells: int
    c1: float
    c2: float
    boundary: str
    kappa: np.ndarray

    @property
    def sites(self) -> int:
        return self.kappa.size + 1

    @property
    def quarter(self) -> int:
        """Number of sites in the first quarter of the lattice (at least one)."""
        return max(1, self.sites // 4)

    def apply_k(self, x: np.ndarray) -> np.ndarray:
        """K x for the symmetric tridiagonal coupling matrix K (zero diagonal)."""
        y = np.zeros_like(x)
        y[:-1] += self.kappa * x[1:]
        y[1:] += self.kappa * x[:-1]
        return y

    def k_dense(self) -> np.ndarray:
        return np.diag(self.kappa, 1) + np.diag(self.kappa, -1)


def make_lattice(cells: int, c1: float, c2: float = 1.0, boundary: str = "paper") -> Lattice:
    """Couplings of the finite chain of ``cells`` unit cells with the given boundary."""
    if boundary not in BOUNDARIES:
        raise ValueError(f"`boundary` must be one of {BOUNDARIES} (got {boundary!r}).")
    if int(cells) < 1:
        raise ValueError(f"`cells` must be a positive integer (got {cells}).")
    sites = 2 * cells - 1 if boundary == "paper" else 2 * cells
    kappa = np.where(np.arange(sites - 1) % 2 == 0, float(c1), float(c2))
    return Lattice(int(cells), float(c1), float(c2), boundary, kappa.astype(float))


# --------------------------------------------------------------------------- general path
def general_residual(x: np.ndarray, lat: Lattice, omega: float, gamma: float, h: float) -> np.ndarray:
    """Interleaved real form of F(psi) (eq:stationary_system): (Re F_0, Im F_0, Re F_1, ...)."""
    u, v = x[0::2], x[1::2]
    r2 = u * u + v * v
    fr = lat.apply_k(u) + r2 * u - omega * u + gamma * v + h * u
    fi = lat.apply_k(v) + r2 * v - omega * v - gamma * u - h * v
    out = np.empty_like(x)
    out[0::2] = fr
    out[1::2] = fi
    return out


def general_jacobian_banded(x: np.ndarray, lat: Lattice, omega: float, gamma: float, h: float) -> np.ndarray:
    """J_F in LAPACK banded storage (2 sub-, 2 super-diagonals) for ``scipy.linalg.solve_banded``.

    ``ab[2 + i - j, j] = J[i, j]``. Per site the 2x2 block is
    [[3u^2 + v^2 - omega + h, 2uv + Gamma], [2uv - Gamma, u^2 + 3v^2 - omega - h]],
    and K couples u_j to u_{j+1} and v_j to v_{j+1} (offset 2 in the interleaved order).
    """
    u, v = x[0::2], x[1::2]
    n = x.size
    ab = np.zeros((5, n))
    ab[2, 0::2] = 3 * u * u + v * v - omega + h
    ab[2, 1::2] = u * u + 3 * v * v - omega - h
    # J[2j, 2j+1] (super-diagonal 1, row 1 of ab, column 2j+1) and J[2j+1, 2j] (sub-diagonal 1)
    ab[1, 1::2] = 2 * u * v + gamma
    ab[3, 0::2] = 2 * u * v - gamma
    # offset-2 couplings: J[i, i+2] = kappa (row 0, column i+2) and J[i+2, i] (row 4, column i)
    k2 = np.repeat(lat.kappa, 2)
    ab[0, 2:] = k2
    ab[4, :-2] = k2
    return ab


def banded_to_dense(ab: np.ndarray, lower: int, upper: int) -> np.ndarray:
    """Dense matrix from LAPACK banded storage ``ab[upper + i - j, j] = A[i, j]``."""
    n = ab.shape[1]
    a = np.zeros((n, n), dtype=ab.dtype)
    for k in range(-lower, upper + 1):
        row = ab[upper - k]
        if k >= 0:
            a[np.arange(n - k), np.arange(k, n)] = row[k:]
        else:
            a[np.arange(-k, n), np.arange(n + k)] = row[: n + k]
    return a


def dense_to_banded(a: np.ndarray, lower: int, upper: int) -> np.ndarray:
    """LAPACK banded storage ``ab[upper + i - j, j] = A[i, j]`` of the band of a dense matrix."""
    n = a.shape[0]
    ab = np.zeros((lower + upper + 1, n), dtype=a.dtype)
    for k in range(-lower, upper + 1):
        d = np.diagonal(a, k)
        if k >= 0:
            ab[upper - k, k:] = d
        else:
            ab[upper - k, : n + k] = d
    return ab


def general_jacobian_dense(x: np.ndarray, lat: Lattice, omega: float, gamma: float, h: float) -> np.ndarray:
    return banded_to_dense(general_jacobian_banded(x, lat, omega, gamma, h), 2, 2)


def linearization_dense(x: np.ndarray, lat: Lattice, omega: float, gamma: float, h: float) -> np.ndarray:
    """L = S J_F (eq:linear_stability_problem) in the interleaved order, as a dense 2M x 2M matrix.

    With psi = u + i v, i dpsi/dT = F(psi) reads du/dT = Im F, dv/dT = -Re F, so the rows of L
    are (J_F row of Im F_j, -J_F row of Re F_j) per site j.
    """
    jac = general_jacobian_dense(x, lat, omega, gamma, h)
    lin = np.empty_like(jac)
    lin[0::2] = jac[1::2]
    lin[1::2] = -jac[0::2]
    return lin


def linearization_banded(x: np.ndarray, lat: Lattice, omega: float, gamma: float, h: float) -> np.ndarray:
    """L in banded storage with 3 sub- and 3 super-diagonals (the row swap widens the band by one)."""
    return dense_to_banded(linearization_dense(x, lat, omega, gamma, h), 3, 3)


# --------------------------------------------------------------------------- phase-locked path
def phase_locked_residual(phi: np.ndarray, lat: Lattice, nu: float) -> np.ndarray:
    """G(phi) = K phi + phi^3 - nu phi (PHYSICS.md section 2): the real M-site equation."""
    return lat.apply_k(phi) + phi**3 - nu * phi


def phase_locked_jacobian_banded(phi: np.ndarray, lat: Lattice, nu: float) -> np.ndarray:
    """K + diag(3 phi^2) - nu I in banded storage with one sub- and one super-diagonal."""
    ab = np.zeros((3, phi.size))
    ab[0, 1:] = lat.kappa
    ab[1] = 3 * phi * phi - nu
    ab[2, :-1] = lat.kappa
    return ab
