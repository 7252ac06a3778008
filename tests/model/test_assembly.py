"""Assembly rules (design.md §2) and twist-grid warnings."""

from __future__ import annotations

import pytest

from common.fabric.exceptions import AssemblyError
from common.model.assembly import check_assembly, grid_warnings, rule_violations
from common.model.sequence import parse_sequence


@pytest.mark.parametrize(
    "text",
    ["H1", "L1", "H1-L1", "H1-H4-L4", "H1-H4-H4-L1-L4-L2", "H3-L4", "H1-L3(pivot=90,port=45)-L1"],
)
def test_valid_sequences_pass(text: str) -> None:
    assert rule_violations(parse_sequence(text)) == []


@pytest.mark.parametrize(
    ("text", "rule", "positions", "fragment"),
    [
        ("L1-L4", 1, (1,), "module 1 is L: the first joint module must be H"),
        ("H1-H4", 1, (2,), "module 2 is H: the last joint module must be L"),
        ("H1-L4-H1-L1", 2, (2, 3), "module 3 (H) follows module 2 (L)"),
        (
            "H1-H1-H1-H1-L1",
            3,
            (1, 2, 3, 4),
            "4 H modules at positions 1, 2, 3, 4: at most epsilon=3",
        ),
        ("H1-L1-L1-L1-L1", 3, (2, 3, 4, 5), "4 L modules at positions 2, 3, 4, 5"),
    ],
)
def test_each_rule_is_named_with_positions(
    text: str, rule: int, positions: tuple[int, ...], fragment: str
) -> None:
    violations = rule_violations(parse_sequence(text))
    assert any(v.rule == rule and v.positions == positions for v in violations), violations
    with pytest.raises(AssemblyError) as info:
        check_assembly(parse_sequence(text))
    assert f"rule {info.value.rule}" in str(info.value)
    assert any(fragment in v.message for v in violations)


def test_several_violations_are_all_reported() -> None:
    violations = rule_violations(parse_sequence("L1-H1-H1-H1-H1"))
    assert {v.rule for v in violations} == {1, 2, 3}


def test_on_grid_twists_give_no_warning() -> None:
    assert grid_warnings(parse_sequence("H3(pivot=-45,port=330)-L4(pivot=90,port=-30)")) == []


def test_port_off_grid_names_both_neighbours() -> None:
    (w,) = grid_warnings(parse_sequence("H1-L3(pivot=90,port=45)-L1"))
    assert (w.position, w.param, w.offset_deg) == (2, "port", 15.0)
    assert w.nearest_deg == (30.0, 60.0)
    assert (
        "module 2 port=45° is off the 30° grid by 15°: nearest realizable 30° or 60°" in w.message
    )


def test_pivot_outside_slot_reports_nearest_end() -> None:
    (w,) = grid_warnings(parse_sequence("H1(pivot=120)-L1"))
    assert w.nearest_deg == (90.0,) and w.offset_deg == 30.0
    assert "outside the slot's -45° to 90°" in w.message


def test_pivot_between_holes_reports_nearest() -> None:
    (w,) = grid_warnings(parse_sequence("H1(pivot=20)-L1"))
    assert w.nearest_deg == (15.0,) and w.offset_deg == pytest.approx(5.0)


def test_check_assembly_returns_warnings_for_valid_sequences() -> None:
    warnings = check_assembly(parse_sequence("H1-L3(pivot=90,port=45)-L1"))
    assert len(warnings) == 1
