"""Space-time pictures of a simulation (the paper's Fig. 6): the amplitude over (site, T)."""

from __future__ import annotations

__all__ = ["plot_spacetime", "save_spacetime"]


def _default_title(ds) -> str:
    a = ds.attrs
    model = "Klein–Gordon chain" if a.get("model") == "kg" else "reduced SSH lattice"
    text = (f"{model}: Γ = {a.get('gamma', float('nan')):g}, h = {a.get('h', float('nan')):g}, "
            f"s = {a.get('branch', '?')}, c1 = {a.get('c1', float('nan')):g}, ω = {a.get('omega', float('nan')):g}")
    if a.get("model") == "kg":
        text += f", ε = {a.get('eps', float('nan')):g}"
    return text


def plot_spacetime(ds, ax=None, title: str | None = None, *, cmap: str = "viridis", vmax: float | None = None,
                   colorbar: bool = True):
    """Draw ``ds.amplitude`` (|psi_n| in reduced units, both models) over site n (1-based) and slow time T.

    Returns the ``QuadMesh`` artist (its ``.axes`` is the axes drawn on), so that a caller composing
    the six panels of Fig. 6 can share one colour scale.
    """
    import matplotlib.pyplot as plt
    import numpy as np

    if ax is None:
        _, ax = plt.subplots(figsize=(5.0, 4.0), layout="constrained")
    amp = np.asarray(ds["amplitude"].values)
    sites = np.asarray(ds["site"].values) + 1
    times = np.asarray(ds["T"].values)
    mesh = ax.pcolormesh(sites, times, amp, shading="nearest", cmap=cmap, vmin=0.0,
                         vmax=vmax if vmax is not None else float(np.nanmax(amp)), rasterized=True)
    from matplotlib.ticker import MaxNLocator

    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_xlabel("site n")
    ax.set_ylabel("T")
    ax.set_title(title if title is not None else _default_title(ds), fontsize="small")
    if colorbar:
        label = r"$|u_n| / (2\sqrt{2}\,\varepsilon)$" if ds.attrs.get("model") == "kg" else r"$|\psi_n|$"
        ax.figure.colorbar(mesh, ax=ax, label=label)
    return mesh


def save_spacetime(ds, path, title: str | None = None, **kw) -> None:
    """Draw ``plot_spacetime`` on a new figure and save it (PNG, PDF, ... from the file suffix)."""
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.0, 4.0), layout="constrained")
    try:
        plot_spacetime(ds, ax=ax, title=title, **kw)
        fig.savefig(path, dpi=150)
    finally:
        plt.close(fig)
