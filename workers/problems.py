"""The two stationary problems in the form the continuation code sees (residual, banded Jacobian, F_p).

``PhaseLockedProblem``: unknown phi (M reals), parameter nu (PHYSICS.md section 2).
``GeneralProblem``: unknown psi interleaved (2M reals), parameter omega (eq:stationary_system). In the
conservative case h = Gamma = 0 the phase symmetry psi -> exp(i theta) psi makes J_F singular; the
equation Im F at the first site is then replaced by the phase condition Im psi_1 = 0. The identity
sum_j Im(conj(psi_j) F_j) = 0 makes the dropped equation hold whenever the others do and Re psi_1 != 0
(PHYSICS.md section 7).
"""

from __future__ import annotations

import numpy as np

from workers.lattice import (
    Lattice,
    general_jacobian_banded,
    general_residual,
    phase_locked_jacobian_banded,
    phase_locked_residual,
)

__all__ = ["PhaseLockedProblem", "GeneralProblem"]


class PhaseLockedProblem:
    bands = (1, 1)

    def __init__(self, lat: Lattice):
        self.lat = lat

    def residual(self, x: np.ndarray, p: float) -> np.ndarray:
        return phase_locked_residual(x, self.lat, p)

    def jacobian(self, x: np.ndarray, p: float) -> np.ndarray:
        return phase_locked_jacobian_banded(x, self.lat, p)

    def dfdp(self, x: np.ndarray, p: float) -> np.ndarray:
        return -x


class GeneralProblem:
    bands = (2, 2)

    def __init__(self, lat: Lattice, gamma: float, h: float):
        self.lat = lat
        self.gamma = float(gamma)
        self.h = float(h)
        self.phase_fix = self.gamma == 0.0 and self.h == 0.0

    def residual(self, x: np.ndarray, p: float) -> np.ndarray:
        f = general_residual(x, self.lat, p, self.gamma, self.h)
        if self.phase_fix:
            f[1] = x[1]
        return f

    def jacobian(self, x: np.ndarray, p: float) -> np.ndarray:
        ab = general_jacobian_banded(x, self.lat, p, self.gamma, self.h)
        if self.phase_fix:
            # row 1 of the matrix: entries J[1, 0..3] sit at ab[2 + 1 - j, j]
            ab[3, 0] = 0.0
            ab[2, 1] = 1.0
            ab[1, 2] = 0.0
            ab[0, 3] = 0.0
        return ab

    def dfdp(self, x: np.ndarray, p: float) -> np.ndarray:
        d = -x.copy()
        if self.phase_fix:
            d[1] = 0.0
        return d
