"""Checks of single CLI values: one-line errors that name the field and what is allowed."""

from __future__ import annotations

import math

from sweep.errors import InputError

__all__ = ["finite", "positive", "positive_int", "choice"]


def finite(name: str, value: float) -> float:
    value = float(value)
    if not math.isfinite(value):
        raise InputError(f"`{name}` must be a finite number (got {value}).")
    return value


def positive(name: str, value: float) -> float:
    value = finite(name, value)
    if value <= 0:
        raise InputError(f"`{name}` must be positive (got {value:g}).")
    return value


def positive_int(name: str, value: int) -> int:
    if int(value) != value or int(value) < 1:
        raise InputError(f"`{name}` must be a positive integer (got {value}).")
    return int(value)


def choice(name: str, value, allowed) -> object:
    if value not in allowed:
        raise InputError(f"`{name}` must be one of {', '.join(map(str, allowed))} (got {value!r}).")
    return value
