"""``common.fabric.cli_types.number``: what a numeric flag accepts, and the error it gives otherwise."""

from __future__ import annotations

import argparse
from collections.abc import Callable

import pytest

from common.fabric.cli_types import number


@pytest.mark.parametrize(
    ("kind", "text", "value"),
    [
        (number("payload", "kg", minimum=0), "0", 0.0),
        (number("payload", "kg", minimum=0), "2.5", 2.5),
        (number("drop rate", minimum=0, maximum=1, exclusive_maximum=True), "0.999", 0.999),
        (number("samples", minimum=1, integer=True), " 12 ", 12),
        (number("azimuth", "deg"), "-400", -400.0),
    ],
)
def test_accepts_values_in_bounds(kind: Callable[[str], float], text: str, value: float) -> None:
    parsed = kind(text)
    assert parsed == value and type(parsed) is type(value)


@pytest.mark.parametrize(
    ("kind", "text", "message"),
    [
        (
            number("payload", "kg", minimum=0),
            "-2",
            "payload '-2': expected a finite number >= 0 kg",
        ),
        (number("payload", "kg", minimum=0), "nan", "payload 'nan': expected a finite number"),
        (number("payload", "kg", minimum=0), "abc", "payload 'abc': expected a finite number"),
        (
            number("drop rate", minimum=0, maximum=1, exclusive_maximum=True),
            "1",
            "drop rate '1': expected a finite number in [0, 1)",
        ),
        (
            number("interval", "s", minimum=0, exclusive_minimum=True),
            "0",
            "interval '0': expected a finite number > 0 s",
        ),
        (number("samples", minimum=1, integer=True), "1.5", "samples '1.5': expected a whole"),
        (
            number("samples", minimum=1, integer=True),
            "9" * 400,
            "expected a whole number >= 1",
        ),  # no overflow
        (number("azimuth", "deg"), "inf", "azimuth 'inf': expected a finite number, in deg"),
        (number("level", maximum=3), "4", "level '4': expected a finite number <= 3"),
    ],
)
def test_refuses_naming_the_value_and_what_was_expected(
    kind: Callable[[str], float], text: str, message: str
) -> None:
    with pytest.raises(argparse.ArgumentTypeError) as info:
        kind(text)
    assert message in str(info.value)
