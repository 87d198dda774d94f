"""Numerics of the driven-damped nonlinear SSH lattice: everything that runs inside one task.

Plain numpy/scipy: no dask, no I/O. See PHYSICS.md for the model and the exact phase-locked reduction.
"""

__version__ = "0.1.0"
