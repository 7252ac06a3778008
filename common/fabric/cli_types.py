"""Argparse value types for numeric flags, with one error shape for every command.

::

    parser.add_argument("--payload", type=number("payload", "kg", minimum=0))
    # moirs info: error: argument --payload: payload '-2': expected a finite number >= 0 kg

Non-finite values (``nan``, ``inf``) are refused: no flag of ours means anything by them.

Joint values and degrees are spelt the same way by every command (issue 24)::

    add_joint_values(parser, "--joints", "--q", help="goal joint angles")
    add_degrees_flag(parser, "--joints")
    # --joints 60,-30,45 --deg  ==  --q 60 -30 45 --degrees
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable

__all__ = ["JointValues", "add_degrees_flag", "add_joint_values", "number", "numbers"]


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


def numbers(name: str, unit: str = "") -> Callable[[str], list[float]]:
    """An argparse ``type`` for finite numbers separated by commas (or spaces), e.g. ``1,-2.5``."""
    expected = f"finite numbers{' in ' + unit if unit else ''}, separated by commas"

    def parse(text: str) -> list[float]:
        try:
            values = [float(v) for v in text.replace(",", " ").split()]
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} {text!r}: expected {expected}") from None
        if not values or not all(math.isfinite(v) for v in values):
            raise argparse.ArgumentTypeError(f"{name} {text!r}: expected {expected}")
        return values

    return parse


class JointValues(argparse.Action):
    """Joint values as one comma-separated word or as several words: ``1,2,3`` or ``1 2 3``."""

    def __call__(
        self,
        parser: argparse.ArgumentParser,
        namespace: argparse.Namespace,
        values: object,
        option_string: str | None = None,
    ) -> None:
        chunks: list[list[float]] = values if isinstance(values, list) else [values]  # type: ignore[list-item]
        setattr(namespace, self.dest, [v for chunk in chunks for v in chunk])


def add_joint_values(
    parser: argparse.ArgumentParser | argparse._ActionsContainer,
    *flags: str,
    help: str,
    dest: str | None = None,
    metavar: str = "Q",
) -> argparse.Action:
    """``flags`` (e.g. ``--joints``, ``--q``) taking joint values either way (see the module)."""
    return parser.add_argument(
        *flags,
        dest=dest or flags[0].lstrip("-").replace("-", "_"),
        nargs="+",
        type=numbers("joint values", "rad, or degrees with --deg"),
        action=JointValues,
        metavar=metavar,
        help=f"{help}: Q1,Q2,... or Q1 Q2 ..., in rad (deg with --deg)",
    )


def add_degrees_flag(parser: argparse.ArgumentParser, *what: str) -> argparse.Action:
    """``--deg``/``--degrees``: read the joint values of ``what`` (flag names) in degrees."""
    return parser.add_argument(
        "--deg",
        "--degrees",
        dest="deg",
        action="store_true",
        help=f"{' and '.join(what)} in degrees",
    )
