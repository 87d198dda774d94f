"""Time evolution of the reduced lattice (eq:ssh-pddnls, in cell form eq:autonomous_ab).

    i dpsi/dT = F(psi) = K psi + |psi|^2 psi - (omega + i Gamma) psi + h conj(psi),

K the symmetric tridiagonal coupling matrix of the finite chain (``workers.lattice``), T the slow time
of the paper (T = eps^2 t / 2 in the pendulum chain's time, PHYSICS.md section 6).

Two integrators: the classical fixed-step fourth-order Runge–Kutta the paper uses (``rk4``) and an
adaptive eighth-order Dormand–Prince (``adaptive``: scipy's DOP853 with tight tolerances).

Invariants and balance laws (derived from the equation; the tests check them):

* Hamiltonian: for Gamma = 0, H = <psi, K psi> + 1/2 sum |psi|^4 - omega P + h sum Re(psi^2) is
  conserved (i dpsi/dT = dH/d conj(psi)); for h = Gamma = 0 also the power P = sum |psi|^2.
* power balance: dP/dT = sum 2 Re(conj(psi) dpsi/dT) = -2 Gamma P + 2 h sum Im(conj(psi)^2).
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "INTEGRATORS",
    "DEFAULT_DT",
    "reduced_rhs",
    "hamiltonian",
    "power",
    "power_source",
    "integrate_reduced",
]

INTEGRATORS = ("rk4", "adaptive")
DEFAULT_DT = 0.01  # RK4 step in T; the linear frequencies are below c1 + c2 + |omega| + max|psi|^2 ~ 3


def reduced_rhs(psi: np.ndarray, kappa: np.ndarray, omega: float, gamma: float, h: float) -> np.ndarray:
    """dpsi/dT = -i F(psi) (eq:ssh-pddnls) for complex ``psi`` of shape (sites,)."""
    kpsi = np.zeros_like(psi)
    kpsi[:-1] += kappa * psi[1:]
    kpsi[1:] += kappa * psi[:-1]
    f = kpsi + (psi.real**2 + psi.imag**2 - omega - 1j * gamma) * psi + h * np.conj(psi)
    return -1j * f


def power(psi: np.ndarray) -> np.ndarray:
    """P = sum_n |psi_n|^2 over the last axis."""
    return np.sum(np.abs(psi) ** 2, axis=-1)


def hamiltonian(psi: np.ndarray, kappa: np.ndarray, omega: float, h: float) -> np.ndarray:
    """H = <psi, K psi> + 1/2 sum |psi|^4 - omega P + h sum Re(psi^2), conserved when Gamma = 0."""
    bond = 2.0 * np.sum(kappa * np.real(np.conj(psi[..., :-1]) * psi[..., 1:]), axis=-1)
    a2 = np.abs(psi) ** 2
    return bond + 0.5 * np.sum(a2 * a2, axis=-1) - omega * np.sum(a2, axis=-1) + h * np.sum(np.real(psi * psi), axis=-1)


def power_source(psi: np.ndarray, gamma: float, h: float) -> np.ndarray:
    """The right-hand side of the power balance: dP/dT = -2 Gamma P + 2 h sum Im(conj(psi)^2)."""
    return -2.0 * gamma * power(psi) + 2.0 * h * np.sum(np.imag(np.conj(psi) ** 2), axis=-1)


def _rk4_block(psi, dt, steps, kappa, omega, gamma, h):
    for _ in range(steps):
        k1 = reduced_rhs(psi, kappa, omega, gamma, h)
        k2 = reduced_rhs(psi + 0.5 * dt * k1, kappa, omega, gamma, h)
        k3 = reduced_rhs(psi + 0.5 * dt * k2, kappa, omega, gamma, h)
        k4 = reduced_rhs(psi + dt * k3, kappa, omega, gamma, h)
        psi = psi + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return psi


def integrate_reduced(psi0: np.ndarray, kappa: np.ndarray, omega: float, gamma: float, h: float, T: float,
                      samples: int, *, integrator: str = "rk4", dt: float = DEFAULT_DT, rtol: float = 1e-10,
                      atol: float = 1e-12, callback=None, chunks: int = 50):
    """Integrate eq:ssh-pddnls from T = 0 to ``T`` and return psi at ``samples`` equally spaced times.

    ``rk4``: fixed step, the largest not above ``dt`` that puts a whole number of steps between output
    times. ``adaptive``: DOP853 with ``rtol``/``atol`` on the real and imaginary parts, evaluated at the
    output times by restarting at each chunk boundary (``chunks`` chunks; the progress ``callback``
    receives the number of output intervals done after each).

    Returns
    -------
    times : (samples,)
    psi : (samples, sites) complex
    info : dict with the integrator's settings and counters
    """
    if integrator not in INTEGRATORS:
        raise ValueError(f"`integrator` must be one of {INTEGRATORS} (got {integrator!r}).")
    if samples < 2:
        raise ValueError(f"`samples` must be at least 2 (got {samples}).")
    if not T > 0:
        raise ValueError(f"`T` must be positive (got {T}).")
    psi = np.array(psi0, dtype=complex)
    m = psi.size
    kappa = np.asarray(kappa, dtype=float)
    intervals = samples - 1
    times = np.linspace(0.0, float(T), samples)
    out = np.empty((samples, m), dtype=complex)
    out[0] = psi
    per_chunk = max(1, -(-intervals // max(1, chunks)))
    if integrator == "rk4":
        if not dt > 0:
            raise ValueError(f"`dt` must be positive (got {dt}).")
        span = T / intervals
        steps = max(1, int(np.ceil(span / dt - 1e-12)))
        step = span / steps
        for k in range(intervals):
            psi = _rk4_block(psi, step, steps, kappa, omega, gamma, h)
            out[k + 1] = psi
            if callback is not None and ((k + 1) % per_chunk == 0 or k + 1 == intervals):
                callback(k + 1)
        return times, out, {"integrator": "rk4", "dt": step, "steps": steps * intervals,
                            "rhs_evaluations": 4 * steps * intervals}

    from scipy.integrate import solve_ivp

    def fun(_t, y):
        p = y[:m] + 1j * y[m:]
        d = reduced_rhs(p, kappa, omega, gamma, h)
        return np.concatenate([d.real, d.imag])

    y = np.concatenate([psi.real, psi.imag])
    nfev = 0
    done = 0
    while done < intervals:
        n = min(per_chunk, intervals - done)
        t_eval = times[done: done + n + 1]
        sol = solve_ivp(fun, (t_eval[0], t_eval[-1]), y, method="DOP853", t_eval=t_eval, rtol=rtol, atol=atol)
        if sol.status != 0:
            raise RuntimeError(f"DOP853 failed at T = {t_eval[0]:g}: {sol.message}")
        nfev += sol.nfev
        out[done + 1: done + n + 1] = (sol.y[:m, 1:] + 1j * sol.y[m:, 1:]).T
        y = sol.y[:, -1]
        done += n
        if callback is not None:
            callback(done)
    return times, out, {"integrator": "adaptive (DOP853)", "rtol": rtol, "atol": atol, "rhs_evaluations": nfev}
