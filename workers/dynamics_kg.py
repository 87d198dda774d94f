"""Time evolution of the full Klein–Gordon pendulum chain (eq:nondim), with the sine kept in full.

    u_n'' + eps^2 Gamma u_n' + [1 - 2 eps^2 h cos(Omega t)] sin u_n
        = eps^2 [kappa_{n-1} (u_{n-1} - u_n) + kappa_n (u_{n+1} - u_n)],    Omega = 2 - eps^2 Delta,

with Delta = omega - c1 - c2 (eq:detuning) and Dirichlet walls u = 0 one site beyond each end: a wall
spring c2 on the left and, on the right, the spring that continues the alternation (c1 for the
"paper" boundary, whose last bond is c2; c2 for the "open" chain, whose last bond is c1). The on-site
part of the discrete Laplacian is then -(c1 + c2) at every site (PHYSICS.md section 6).

Time scale (PHYSICS.md section 6): the reduced model's slow time is T = eps^2 t / 2, so a reduced
time T is t = 2 T / eps^2 here and a reduced eigenvalue lambda is a growth rate eps^2 lambda / 2.

Initial data from a reduced state psi: u(0) = 2 sqrt(2) eps Re psi, u'(0) = -2 sqrt(2) eps Im psi.
The complex envelope is read back by demodulation at the drive's half frequency Omega / 2:

    psi_KG(t) = (u - i u' / (Omega / 2)) exp(-i Omega t / 2) / (2 sqrt(2) eps),

exact for u = 2 sqrt(2) eps Re(psi e^{i Omega t / 2}) with constant psi; for a slowly varying psi the
error is O(eps^2) relative (the slow derivative and the third harmonic of the sine).

Integrator: a splitting adapted to the near-integrable structure (Laskar & Robutel's SABA_n,
Celest. Mech. 80, 39 (2001)). The chain is written as u'' = -u + g(u, u', t) with the small part

    g = u - [1 - 2 eps^2 h cos(Omega t)] sin u + eps^2 (K u - (c1 + c2) u) - eps^2 Gamma u',

of relative size O(eps^2) for u = O(eps). The harmonic rotation u'' = -u (with t advancing) is solved
exactly; the "kick", in which only u' moves (du'/dt = g with u and t frozen, damping included), is
solved exactly too: u' <- u' e^{-c tau} + g_0 (1 - e^{-c tau}) / c with c = eps^2 Gamma and g_0 the
undamped part of g. SABA_n puts the n kicks at the Gauss-Legendre nodes of each step with the Gauss
weights; its error is O(eps^2 dt^(2n) + eps^4 dt^2) instead of the O(dt^4) of RK4 with the O(1) fast
frequency (at the default step the second term dominates: the measured error is O(dt^2) with a small
constant, an envelope error of about 4e-6 over t = 5e5 at eps = 0.02). That matters: a phase error delta in
the fast frequency shifts the slow detuning by 2 delta / eps^2, so at eps = 0.02 a generic fixed-step
scheme needs a tiny step. The loop is compiled with numba (``cache=True``), with the output decimated on
the fly (u and u' stored only at the sample times).
"""

from __future__ import annotations

import math

import numpy as np

__all__ = [
    "KGParameters",
    "kg_parameters",
    "saba_coefficients",
    "initial_condition",
    "demodulate",
    "kg_force",
    "integrate_kg",
    "DEFAULT_DT",
    "DEFAULT_ORDER",
    "SERIES_MAX",
]

DEFAULT_DT = 0.25  # fast time step (the fast period is 2 pi); see tests/benchmarks/bench_kg.py
DEFAULT_ORDER = 2  # SABA_2: two kicks per step, error O(eps^2 dt^4 + eps^4 dt^2)


class KGParameters:
    """Everything the compiled kernel needs, derived once from the reduced-model parameters."""

    def __init__(self, kappa: np.ndarray, diag: np.ndarray, eps: float, omega: float, c1: float, c2: float,
                 gamma: float, h: float):
        self.kappa = np.ascontiguousarray(kappa, dtype=float)
        self.diag = np.ascontiguousarray(diag, dtype=float)  # on-site Laplacian part, -(c1 + c2) everywhere
        self.eps = float(eps)
        self.eps2 = self.eps * self.eps
        self.omega = float(omega)
        self.gamma = float(gamma)
        self.h = float(h)
        self.delta = self.omega - c1 - c2  # eq:detuning
        self.drive_frequency = 2.0 - self.eps2 * self.delta  # Omega / Omega_0 = 2 - eps^2 Delta

    @property
    def carrier(self) -> float:
        """The oscillation frequency of a phase-locked state: Omega / 2."""
        return 0.5 * self.drive_frequency


def kg_parameters(lat, eps: float, omega: float, gamma: float, h: float) -> KGParameters:
    """Parameters of eq:nondim for a ``workers.lattice.Lattice`` with the walls of PHYSICS.md section 6."""
    if not eps > 0:
        raise ValueError(f"`eps` must be positive (got {eps}).")
    left_wall = lat.c2
    right_wall = lat.c1 if lat.boundary == "paper" else lat.c2
    springs = np.concatenate([[left_wall], lat.kappa, [right_wall]])
    diag = -(springs[:-1] + springs[1:])
    return KGParameters(lat.kappa, diag, eps, omega, lat.c1, lat.c2, gamma, h)


def saba_coefficients(order: int) -> tuple[np.ndarray, np.ndarray]:
    """SABA_n: rotation fractions c (n + 1 of them, summing to 1) and kick weights d (n, summing to 1).

    The kicks sit at the n-point Gauss-Legendre nodes x_i of [0, 1] with its weights:
    c = (x_1, x_2 - x_1, ..., 1 - x_n), d = w. n = 1 is the Strang splitting.
    """
    if order < 1:
        raise ValueError(f"`order` must be a positive integer (got {order}).")
    x, w = np.polynomial.legendre.leggauss(order)
    x = 0.5 * (x + 1.0)
    w = 0.5 * w
    c = np.diff(np.concatenate([[0.0], x, [1.0]]))
    return c, w


def initial_condition(psi: np.ndarray, eps: float) -> tuple[np.ndarray, np.ndarray]:
    """u(0) = 2 sqrt(2) eps Re psi, u'(0) = -2 sqrt(2) eps Im psi (PHYSICS.md section 6)."""
    scale = 2.0 * np.sqrt(2.0) * eps
    return scale * np.real(psi).astype(float), -scale * np.imag(psi).astype(float)


def demodulate(u: np.ndarray, v: np.ndarray, t, params: KGParameters) -> np.ndarray:
    """Complex envelope in reduced units: (u - i u' / (Omega/2)) e^{-i Omega t / 2} / (2 sqrt(2) eps).

    ``u`` and ``v`` have shape (..., sites) and ``t`` broadcasts against their leading axes.
    """
    w = params.carrier
    t = np.asarray(t, dtype=float)[..., None] if np.ndim(t) else float(t)
    z = (u - 1j * v / w) * np.exp(-1j * w * t)
    return z / (2.0 * np.sqrt(2.0) * params.eps)


def kg_force(u: np.ndarray, v: np.ndarray, t: float, params: KGParameters) -> np.ndarray:
    """u'' of eq:nondim (plain numpy; the reference right-hand side for tests and for solve_ivp)."""
    ku = np.zeros_like(u)
    ku[:-1] += params.kappa * u[1:]
    ku[1:] += params.kappa * u[:-1]
    lap = ku + params.diag * u
    drive = 1.0 - 2.0 * params.eps2 * params.h * np.cos(params.drive_frequency * t)
    return -params.eps2 * params.gamma * v - drive * np.sin(u) + params.eps2 * lap


# --------------------------------------------------------------------------- compiled kernel
SERIES_MAX = 0.5  # |u| up to which sin u is summed as a series (to below 1e-19 relative), np.sin beyond
# (u - sin u) / u^3 = sum_k (-1)^k u^(2k) / (2k + 3)!, k = 0..6; the first term left out is u^17 / 17!
_SERIES = tuple((-1) ** k / math.factorial(2 * k + 3) for k in range(7))


def _kernel():
    from numba import njit

    c0, c1, c2, c3, c4, c5, c6 = _SERIES
    umax = SERIES_MAX

    # fastmath without nnan/ninf: a blow-up still ends in NaN/inf, and the polynomial may be contracted
    @njit(cache=True, fastmath={"reassoc", "contract", "nsz", "arcp"})
    def run(u, v, t0, dt, steps_per_sample, samples, kappa, diag, eps2, hdrive, big_omega,
            rot_cos, rot_sin, kick_decay, kick_gain, nodes, out_u, out_v):
        """Advance (u, v) by ``samples`` blocks of ``steps_per_sample`` SABA steps, storing each block's end.

        rot_cos/rot_sin: rotations of the n + 1 sub-steps, with index n + 1 the merged last + first
        rotation between consecutive steps; kick_decay/kick_gain: exact damped kick of each node;
        nodes: kick times within a step (fractions of dt).

        The on-site force u - D sin u = (1 - D) u + D (u - sin u) is summed with the series of
        u - sin u where |u| <= umax (branch-free, so the loop vectorizes; exact to round-off, and without
        the cancellation of u - sin u) and with np.sin elsewhere: the full sine either way.
        """
        m = u.size
        nk = nodes.size
        g = np.empty(m)
        step = 0
        for s in range(samples):
            # first rotation of the block
            c, sn = rot_cos[0], rot_sin[0]
            for j in range(m):
                uj = u[j]
                u[j] = c * uj + sn * v[j]
                v[j] = -sn * uj + c * v[j]
            for k in range(steps_per_sample):
                tstep = t0 + step * dt
                for i in range(nk):
                    t = tstep + nodes[i] * dt
                    drive = 1.0 - 2.0 * eps2 * hdrive * np.cos(big_omega * t)
                    lin = 1.0 - drive
                    amax = 0.0
                    for j in range(m):
                        x = u[j]
                        x2 = x * x
                        p = (((((c6 * x2 + c5) * x2 + c4) * x2 + c3) * x2 + c2) * x2 + c1) * x2 + c0
                        g[j] = (lin + eps2 * diag[j]) * x + drive * (x * x2 * p)
                        amax = max(amax, abs(x))
                    if amax > umax:
                        for j in range(m):
                            x = u[j]
                            if abs(x) > umax:
                                g[j] = x - drive * np.sin(x) + eps2 * diag[j] * x
                    for j in range(m - 1):
                        g[j] += eps2 * kappa[j] * u[j + 1]
                    for j in range(1, m):
                        g[j] += eps2 * kappa[j - 1] * u[j - 1]
                    a, b = kick_decay[i], kick_gain[i]
                    for j in range(m):
                        v[j] = a * v[j] + b * g[j]
                    # rotation after kick i: inner ones, the merged one between steps, none at the block end
                    if i < nk - 1:
                        r = i + 1
                    elif k < steps_per_sample - 1:
                        r = nk + 1
                    else:
                        r = -1
                    if r >= 0:
                        c, sn = rot_cos[r], rot_sin[r]
                        for j in range(m):
                            uj = u[j]
                            u[j] = c * uj + sn * v[j]
                            v[j] = -sn * uj + c * v[j]
                step += 1
            # last rotation of the block
            c, sn = rot_cos[nk], rot_sin[nk]
            for j in range(m):
                uj = u[j]
                u[j] = c * uj + sn * v[j]
                v[j] = -sn * uj + c * v[j]
            for j in range(m):
                out_u[s, j] = u[j]
                out_v[s, j] = v[j]
        return step

    return run


_RUN = None


def _get_kernel():
    global _RUN
    if _RUN is None:
        _RUN = _kernel()
    return _RUN


def integrate_kg(u0: np.ndarray, v0: np.ndarray, params: KGParameters, t_end: float, samples: int, *,
                 dt: float = DEFAULT_DT, order: int = DEFAULT_ORDER, callback=None, chunk: int | None = None):
    """Integrate eq:nondim from t = 0 to ``t_end``, returning u and u' at ``samples`` equally spaced times.

    The step is the largest one not above ``dt`` that puts an integer number of steps between output
    times. ``callback(done_samples)`` is called after each chunk of samples (for a progress bar).

    Returns
    -------
    t : (samples,) times, from 0 to t_end
    u, v : (samples, sites) displacement and velocity at those times
    info : dict with the step used, the number of steps and the method
    """
    if samples < 2:
        raise ValueError(f"`samples` must be at least 2 (got {samples}).")
    if not t_end > 0:
        raise ValueError(f"`t_end` must be positive (got {t_end}).")
    if not dt > 0:
        raise ValueError(f"`dt` must be positive (got {dt}).")
    intervals = samples - 1
    span = t_end / intervals
    steps_per_sample = max(1, int(np.ceil(span / dt - 1e-12)))
    step = span / steps_per_sample
    c, d = saba_coefficients(order)
    angles = np.concatenate([c, [c[-1] + c[0]]]) * step
    rot_cos, rot_sin = np.cos(angles), np.sin(angles)
    damping = params.eps2 * params.gamma
    tau = d * step
    decay = np.exp(-damping * tau)
    gain = -np.expm1(-damping * tau) / damping if damping > 0 else tau.copy()
    nodes = np.cumsum(c[:-1])
    m = u0.size
    u = np.array(u0, dtype=float)
    v = np.array(v0, dtype=float)
    out_u = np.empty((samples, m))
    out_v = np.empty((samples, m))
    out_u[0], out_v[0] = u, v
    run = _get_kernel()
    chunk = chunk or max(1, min(intervals, int(2e6 // max(1, steps_per_sample * m)) or 1))
    done = 0
    while done < intervals:
        n = min(chunk, intervals - done)
        t0 = done * span
        # the kernel counts steps from 0 in each call; t0 is the exact start of the chunk
        run(u, v, t0, step, steps_per_sample, n, params.kappa, params.diag, params.eps2, params.h,
            params.drive_frequency, rot_cos, rot_sin, decay, gain, nodes,
            out_u[1 + done: 1 + done + n], out_v[1 + done: 1 + done + n])
        done += n
        if callback is not None:
            callback(done)
    t = np.linspace(0.0, t_end, samples)
    info = {"dt": step, "steps": steps_per_sample * intervals, "order": order,
            "method": f"SABA_{order} splitting (exact rotation + exact damped kicks), numba"}
    return t, out_u, out_v, info
