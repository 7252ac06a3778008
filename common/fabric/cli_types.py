"""Argparse value types for numeric flags, with one error shape for every command.

::

    parser.add_argument("--payload", type=number("payload", "kg", minimum=0))
    # moirs info: error: argument --payload: payload '-2': expected a finite number >= 0 kg

Non-finite values (``nan``, ``inf``) are refused: no flag of ours means anything by them.
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable

__all__ = ["number"]


def _expected(
    unit: str,
    minimum: float | None,
    maximum: float | None,
    integer: bool,
    exclusive_minimum: bool,
    exclusive_maximum: bool,
) -> str:
    words = ["a whole number" if integer else "a finite number"]
    if minimum is not None and maximum is not None:
        low, high = "(" if exclusive_minimum else "[", ")" if exclusive_maximum else "]"
        words.append(f"in {low}{minimum:g}, {maximum:g}{high}")
    elif minimum is not None:
        words.append(f"{'>' if exclusive_minimum else '>='} {minimum:g}")
    elif maximum is not None:
        words.append(f"{'<' if exclusive_maximum else '<='} {maximum:g}")
    elif unit:
        words[-1] += ", in"
    if unit:
        words.append(unit)
    return " ".join(words)


def number(
    name: str,
    unit: str = "",
    *,
    minimum: float | None = None,
    maximum: float | None = None,
    integer: bool = False,
    exclusive_minimum: bool = False,
    exclusive_maximum: bool = False,
) -> Callable[[str], float]:
    """An argparse ``type`` that reads a finite number within the bounds given.

    ``name`` and ``unit`` only word the error, e.g. ``drop rate '1.5': expected a finite
    number in [0, 1)``; with ``integer`` it reads a whole number and returns an ``int``.
    """
    expected = _expected(unit, minimum, maximum, integer, exclusive_minimum, exclusive_maximum)

    def parse(text: str) -> float:
        try:
            value: float = int(text) if integer else float(text)
            ok = math.isfinite(value)
        except (ValueError, OverflowError):  # OverflowError: an int too large for a float
            value, ok = math.nan, False
        if ok and minimum is not None:
            ok = value > minimum if exclusive_minimum else value >= minimum
        if ok and maximum is not None:
            ok = value < maximum if exclusive_maximum else value <= maximum
        if not ok:
            raise argparse.ArgumentTypeError(f"{name} {text!r}: expected {expected}")
        return value

    return parse
