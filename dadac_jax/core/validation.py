"""The checks a config or a constructor makes of its arguments, in one place.

Each raises a ``ValueError`` that names the argument and the bad value, so
bad input fails early, at the call that made it, never deep inside XLA.
"""

from __future__ import annotations

import math
import numbers
from typing import Optional

__all__ = ["check_int", "check_number", "is_number"]


def is_number(x) -> bool:
    """A real number that is not a bool."""
    return isinstance(x, numbers.Real) and not isinstance(x, bool)


def check_int(name: str, value, minimum: int = 1, allow_none: bool = False) -> Optional[int]:
    """``value`` as an int when it is an integer >= ``minimum`` (or None when
    ``allow_none``); a ValueError naming ``name`` and ``value`` otherwise."""
    if value is None and allow_none:
        return None
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < minimum:
        what = {1: "a positive integer", 0: "a non-negative integer"}.get(
            minimum, f"an integer >= {minimum}")
        raise ValueError(f"{name} must be {what}{' or None' if allow_none else ''}, "
                         f"got {value!r}")
    return int(value)


def check_number(name: str, value, low: Optional[float] = None, high: Optional[float] = None,
                 low_open: bool = True, allow_none: bool = False, high_open: bool = False):
    """``value`` when it is a finite number in the interval (``low_open``:
    ``low < value``, else ``low <= value``; ``high_open``: ``value < high``,
    else ``value <= high``); a ValueError naming ``name`` and ``value`` otherwise."""
    if value is None and allow_none:
        return None
    ok = is_number(value) and math.isfinite(value)
    if ok and low is not None:
        ok = value > low if low_open else value >= low
    if ok and high is not None:
        ok = value < high if high_open else value <= high
    if not ok:
        if low is not None and high is not None:
            what = f"in {'(' if low_open else '['}{low:g}, {high:g}{')' if high_open else ']'}"
        elif low == 0 and low_open:
            what = "a positive finite number"
        elif low is not None:
            what = f"a finite number {'>' if low_open else '>='} {low:g}"
        else:
            what = "a finite number"
        raise ValueError(f"{name} must be {what}{' or None' if allow_none else ''}, got {value!r}")
    return value


def check_loss(name: str, value) -> float:
    """A packet-loss probability: a number in [0, 1) (a channel that loses
    every packet delivers nothing), as a float; a ValueError naming it otherwise."""
    return float(check_number(name, value, low=0.0, high=1.0, low_open=False, high_open=True))
