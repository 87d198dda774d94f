"""Checks of single CLI values: one-line errors that name the field and what is allowed."""

from __future__ import annotations

import argparse
import math

from sweep.errors import InputError

__all__ = ["finite", "positive", "positive_int", "choice", "float_arg", "int_arg", "int_at_least"]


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


# ---------------------------------------------------------------- argparse types
def float_arg(text: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None


def int_arg(text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None


def int_at_least(name: str, minimum: int, maximum: int | None = None):
    """An argparse type: an integer >= ``minimum`` (and <= ``maximum`` if given; argparse names the option
    ``name`` in its one-line error)."""
    what = "a positive integer" if minimum == 1 else "a non-negative integer" if minimum == 0 \
        else f"an integer >= {minimum}"
    if maximum is not None:
        what = f"an integer from {minimum} to {maximum}"

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be {what} (got {text!r})") from None
        if value < minimum or (maximum is not None and value > maximum):
            raise argparse.ArgumentTypeError(f"must be {what} (got {value})")
        return value

    return parse



_DURATION_UNITS = {"s": 1, "m": 60, "h": 3600, "d": 86400, "w": 7 * 86400}


def duration_arg(text: str) -> float:
    """An argparse type: a positive duration in seconds from ``90s``, ``30m``, ``12h``, ``30d`` or ``2w``."""
    t = text.strip().lower()
    try:
        if not t or t[-1] not in _DURATION_UNITS:
            raise ValueError
        value = float(t[:-1]) * _DURATION_UNITS[t[-1]]
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a duration like 90s, 30m, 12h, 30d or 2w (got {text!r})") from None
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"must be a positive duration (got {text!r})")
    return value
