"""Profile (Re and Im of psi_n) and linearization spectrum of one state: the paper's Fig. 4 panels."""

from __future__ import annotations

import numpy as np

__all__ = ["plot_state", "save_state_figure", "state_title"]


def state_title(state) -> str:
    return (f"s = {state.branch:+d}, (Γ, h) = ({state.gamma:g}, {state.h:g}), "
            f"c1 = {state.c1:g}, ω = {state.omega:g}")


def plot_state(state, axes=None):
    """Draw Re psi_n, Im psi_n and the spectrum in the complex plane; returns the axes.

    The arrays handed to matplotlib are exactly ``state.psi.real``, ``state.psi.imag`` and
    ``state.spectrum.eigenvalues``.
    """
    import matplotlib.pyplot as plt

    if axes is None:
        _, axes = plt.subplots(1, 3, figsize=(11, 3.2), constrained_layout=True)
    ax_re, ax_im, ax_sp = axes
    n = np.arange(1, state.psi.size + 1)
    ax_re.plot(n, state.psi.real, "o-", ms=3, lw=0.8, color="C0")
    ax_re.set(xlabel="site n", ylabel="Re ψ_n")
    ax_im.plot(n, state.psi.imag, "o-", ms=3, lw=0.8, color="C1")
    ax_im.set(xlabel="site n", ylabel="Im ψ_n")
    lam = state.spectrum.eigenvalues
    ax_sp.axvline(0.0, color="0.6", lw=0.8)
    if state.gamma:
        ax_sp.axvline(-state.gamma, color="0.8", lw=0.8, ls="--")
    ax_sp.plot(lam.real, lam.imag, ".", ms=4, color="k")
    lead = state.spectrum.leading
    ax_sp.plot([lead.real, lead.real], [lead.imag, -lead.imag], "o", mfc="none", ms=8, color="C3",
               label=f"max Re λ = {lead.real:.3g}")
    ax_sp.set(xlabel="Re λ", ylabel="Im λ")
    ax_sp.legend(loc="best", fontsize=8)
    ax_re.set_title(state_title(state), fontsize=9, loc="left")
    return axes


def save_state_figure(state, path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    axes = plot_state(state)
    axes[0].figure.savefig(path, dpi=120)
    plt.close(axes[0].figure)
