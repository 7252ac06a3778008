"""The sequence notation of design.md §1: parsing, canonical formatting, errors."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from common.fabric.exceptions import SequenceError
from common.model.sequence import Unit, format_sequence, model_id, parse_sequence, parse_unit


def test_parses_the_design_examples() -> None:
    seq = parse_sequence("H1-L3(pivot=90,port=45)-L1")
    assert seq.units == (
        Unit("H", 1),
        Unit("L", 3, pivot_deg=90.0, port_deg=45.0),
        Unit("L", 1),
    )
    assert [u.k for u in parse_sequence("H1-H4-L4").units] == [1, 4, 4]


def test_white_space_negative_and_fractional_angles() -> None:
    seq = parse_sequence("  H4 ( pivot = -45 , port=-22.5 ) -  L1 ")
    assert seq.units[0] == Unit("H", 4, pivot_deg=-45.0, port_deg=-22.5)
    assert format_sequence(seq) == "H4(pivot=-45,port=-22.5)-L1"


def test_canonical_format_orders_params_and_drops_zeros() -> None:
    seq = parse_sequence("H3(port=30,pivot=15)-L2(pivot=0)-L4(pivot=-0.0)")
    assert format_sequence(seq) == "H3(pivot=15,port=30)-L2-L4"


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("H5", "unit type 5 in token 1 'H5': expected 1-4"),
        ("H1-X2", "unit kind 'X' in token 2 'X2': expected H or L"),
        ("", "empty sequence"),
        ("   ", "empty sequence"),
        ("H1--L1", "empty token 2"),
        ("H1-", "empty token 2"),
        ("H", "missing unit type in token 1 'H': expected 1-4"),
        (
            "H1-L3(twist=5)",
            "unknown parameter 'twist' in token 2 'L3(twist=5)': expected pivot or port",
        ),
        ("H3(pivot=abc)", "value 'abc' of pivot in token 1 'H3(pivot=abc)': expected a number"),
        ("H3(pivot=nan)", "value 'nan' of pivot"),
        ("H3(pivot=inf)", "value 'inf' of pivot"),
        ("H3(pivot=1,pivot=2)", "parameter 'pivot' given twice"),
        ("H3(pivot)", "parameter 'pivot' in token 1 'H3(pivot)': expected NAME=DEGREES"),
        ("H3()", "empty parameter list in token 1"),
        ("H3(pivot=1", "unclosed '('"),
        ("H3)pivot=1", "unbalanced ')'"),
        ("H1(port=30)", "port twist 30 on unit type 1 in token 1 'H1(port=30)'"),
        ("H4-L2(port=-30)", "port twist -30 on unit type 2 in token 2"),
        ("h1", "unit kind 'h' in token 1 'h1': expected H or L"),
        ("H12", "unit type 12 in token 1 'H12': expected 1-4"),
    ],
)
def test_errors_name_token_position_and_expectation(text: str, message: str) -> None:
    with pytest.raises(SequenceError) as info:
        parse_sequence(text)
    assert message in str(info.value)


def test_error_carries_token_index() -> None:
    with pytest.raises(SequenceError) as info:
        parse_sequence("H1-H4-L9")
    assert info.value.token_index == 3
    assert info.value.token == "L9"
    assert info.value.position == 6


def test_non_string_is_rejected_with_its_value() -> None:
    with pytest.raises(SequenceError, match="42"):
        parse_sequence(42)  # type: ignore[arg-type]


def test_parse_unit_needs_exactly_one_unit() -> None:
    assert parse_unit("L4(port=30)") == Unit("L", 4, port_deg=30.0)
    with pytest.raises(SequenceError, match="expected exactly one"):
        parse_unit("L4-L1")


def test_model_id_is_stable_and_canonical() -> None:
    a = model_id(parse_sequence("H1-L3(pivot=90,port=45)-L1"))
    b = model_id(parse_sequence(" H1 - L3(port=45.0, pivot=90) - L1 "))
    assert a == b and a.startswith("mod3-")
    assert a != model_id(parse_sequence("H1-L3(pivot=90,port=30)-L1"))


angles = st.one_of(
    st.sampled_from([0.0, 15.0, -45.0, 90.0, 30.0, 330.0]),
    st.floats(-720, 720, allow_nan=False, allow_infinity=False),
)


@st.composite
def units(draw: st.DrawFn) -> Unit:
    k = draw(st.integers(1, 4))
    port = draw(angles) if k in (3, 4) else 0.0
    return Unit(draw(st.sampled_from("HL")), k, draw(angles) + 0.0, port + 0.0)


@given(st.lists(units(), min_size=1, max_size=6))
def test_format_parse_round_trip(unit_list: list[Unit]) -> None:
    from common.model.sequence import Sequence

    text = format_sequence(Sequence(tuple(unit_list)))
    parsed = parse_sequence(text)
    assert parsed.units == tuple(unit_list)
    assert format_sequence(parsed) == text
