"""Errors of the sweep package.

    SweepError                 base of everything this package raises on purpose
    ├── InputError             bad user input (CLI arguments, spec fields): exit code 2, one line
    │   └── SpecError          a campaign spec that does not validate
    ├── StoreError             an atlas store that cannot be used as asked (locked, other spec, torn)
    └── ClusterError           the dask cluster could not be reached or started
"""

from __future__ import annotations

__all__ = ["SweepError", "InputError", "SpecError", "StoreError", "ClusterError"]


class SweepError(Exception):
    """Base class: the message is one line a user can act on."""


class InputError(SweepError, ValueError):
    """Bad input; the CLI exits with code 2 and prints the message."""


class SpecError(InputError):
    """A campaign spec that does not validate (names the field, the value and what is allowed)."""


class StoreError(SweepError):
    """The atlas store cannot be used as asked."""


class ClusterError(SweepError):
    """The dask cluster could not be reached or started."""
