"""sweep: stability atlases of topological edge solitons in the driven-damped nonlinear SSH lattice."""

from workers import __version__

__all__ = ["__version__"]
