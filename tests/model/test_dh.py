"""DH tables: files, extraction, the paper's DH -> sequence rules and their fidelity."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from common.fabric.exceptions import DHError
from common.model.catalogue import default_catalogue
from common.model.dh import DHRow, DHTable, dh_axes, dh_from_axes, load_dh, parse_dh
from common.model.dh_sequence import dh_to_sequence, sequence_to_dh
from common.model.kinematics import build_model, joint_axes
from common.model.sequence import Sequence, Unit

angle = st.floats(-math.pi + 0.05, math.pi - 0.05)


@st.composite
def canonical_tables(draw: st.DrawFn) -> DHTable:
    """Tables already in the extraction's convention (docs/dh-conversion.md)."""
    n = draw(st.integers(1, 6))
    rows = []
    for i in range(n):
        kind = draw(st.sampled_from(["skew", "intersecting", "parallel"]))
        theta = draw(angle)
        if kind == "intersecting":  # a = 0: x = z x z', so 0 < alpha < pi
            row = DHRow(
                0.0, draw(st.floats(0.05, math.pi - 0.05)), draw(st.floats(-0.5, 0.5)), theta
            )
        elif kind == "parallel":  # the normal through the previous origin: d = 0 (not the tool row)
            d = draw(st.floats(-0.5, 0.5)) if i == n - 1 else 0.0
            row = DHRow(draw(st.floats(0.02, 0.5)), draw(st.sampled_from([0.0, math.pi])), d, theta)
        else:
            alpha = draw(angle.filter(lambda a: 0.05 < abs(a) < math.pi - 0.05))
            row = DHRow(draw(st.floats(0.02, 0.5)), alpha, draw(st.floats(-0.5, 0.5)), theta)
        rows.append(row)
    # Frame 0 is the base with z on axis 1: theta_1 measures from the base x axis.
    return DHTable(tuple(rows))


def _same(a: float, b: float, tol: float = 1e-7) -> bool:
    return abs((a - b + math.pi) % (2 * math.pi) - math.pi) < tol


@settings(max_examples=60)
@given(canonical_tables())
def test_dh_table_round_trip_through_its_axes(table: DHTable) -> None:
    points, dirs, tool = dh_axes(table)
    back = dh_from_axes(points, dirs, tool)
    for t, b in zip(table.rows, back.rows, strict=True):
        assert b.a_m == pytest.approx(t.a_m, abs=1e-9) and b.d_m == pytest.approx(t.d_m, abs=1e-9)
        assert _same(b.alpha_rad, t.alpha_rad) and _same(b.theta_rad, t.theta_rad)


@st.composite
def rule_sequences(draw: st.DrawFn) -> Sequence:
    """Sequences in the form the paper's rules produce: a link carries the skew twist as a
    port twist; without a link, the next unit's pivot gives an intersecting twist."""
    n = draw(st.integers(2, 6))
    heavy = min(3, n - 1)
    kinds = ["H"] * heavy + ["L"] * (n - heavy)
    link = [draw(st.booleans()) for _ in range(n)]
    ip2 = [draw(st.booleans()) for _ in range(n)]
    pivots = [0.0]
    for i in range(1, n):
        if link[i - 1]:
            pivots.append(0.0)
        else:
            nonzero = st.floats(-45, 90).filter(lambda b: abs(b) > 1)
            # No link and no twist stacks axes: only on Ip1 are they then one line (a = 0).
            pivot = draw(nonzero if ip2[i] else st.one_of(st.just(0.0), nonzero))
            pivots.append(pivot)
    units = []
    for i in range(n):
        port = draw(st.sampled_from([0.0, 30.0, -60.0, 90.0, 150.0, 180.0])) if link[i] else 0.0
        k = (4 if ip2[i] else 3) if link[i] else (2 if ip2[i] else 1)
        units.append(Unit(kinds[i], k, pivot_deg=pivots[i], port_deg=port))
    return Sequence(tuple(units))


@settings(max_examples=40)
@given(rule_sequences())
def test_sequence_to_dh_to_sequence_keeps_the_axis_geometry(seq: Sequence) -> None:
    conversion = dh_to_sequence(sequence_to_dh(seq), continuous=True)
    assert max(conversion.max_errors(include_tool=True)) < 1e-7
    again, before = sequence_to_dh(conversion.sequence), sequence_to_dh(seq)
    for a, b in zip(before.rows, again.rows, strict=True):
        assert (a.a_m, a.d_m) == pytest.approx((b.a_m, b.d_m), abs=1e-7)
        assert _same(a.alpha_rad, b.alpha_rad)


def test_extraction_handles_parallel_and_intersecting_axes() -> None:
    # H1 then L1(pivot=90): intersecting at right angles; L4 after L1 (no link): parallel.
    seq = Sequence((Unit("H", 1), Unit("L", 1, pivot_deg=90), Unit("L", 4)))
    rows = sequence_to_dh(seq).rows
    cat = default_catalogue()
    assert rows[0].a_m == pytest.approx(0) and rows[0].alpha_rad == pytest.approx(math.pi / 2)
    # axes 1 and 2 meet at unit 2's pivot: z01 + z12 of unit 1, then z01 of unit 2
    assert rows[0].d_m == pytest.approx(cat.unit_types[1].z01_m * 2 + cat.unit_types[1].z12_m)
    assert rows[1].alpha_rad == pytest.approx(0) and rows[1].a_m == pytest.approx(
        -cat.unit_types[4].x01_m
    )
    assert rows[1].d_m == pytest.approx(0)  # parallel: the convention puts the normal at the origin
    _, dirs = joint_axes(build_model(seq), np.zeros(3))
    assert abs(dirs[1] @ dirs[2]) == pytest.approx(1)


def test_batched_search_agrees_with_reference_kinematics() -> None:
    table = DHTable(
        (DHRow(0, -math.pi / 2, 0.148, 0), DHRow(0.3, 2.36, 0, 0), DHRow(0, 0, 0.075, 0))
    )
    conv = dh_to_sequence(table, continuous=True)
    target = dh_from_axes(*dh_axes(table))
    realized = sequence_to_dh(conv.sequence)
    for r, t, z in zip(conv.rows, target.rows, realized.rows, strict=True):
        assert r.realized == pytest.approx((z.a_m, z.alpha_rad, z.d_m))
        assert r.error_a_m == pytest.approx(abs(t.a_m - z.a_m))


def test_rules_on_the_papers_example_a() -> None:
    rows = [
        (0, -math.pi / 2, 0.148),
        (0.3, 0.26, 0),
        (0.3, 0, 0),
        (0.3, 0.26, 0),
        (0.3, math.pi / 2, 0),
        (0, 0, 0.075),
    ]
    table = DHTable(tuple(DHRow(a, al, d, 0.0) for a, al, d in rows))
    discrete, exact = dh_to_sequence(table), dh_to_sequence(table, continuous=True)
    for conv in (discrete, exact):
        units = conv.sequence.units
        assert "".join(u.kind for u in units) == "HHHLLL"
        # Rule 1: a != 0 -> a link module (types 3, 4); rule 4: a = 0 -> none.
        assert [u.k in (3, 4) for u in units] == [a != 0 for a, _, _ in rows]
        assert units[1].pivot_deg == 90  # rule 2: alpha_1 on intersecting axes
        assert units[4].port_deg == 90  # rule 3: alpha_5 as a port twist
        # The catalogue's link is 0.22 m (0.19 m into Ip2): a = 0.3 cannot be realized.
        assert conv.rows[1].error_a_m == pytest.approx(0.08)
    grid = default_catalogue().twist_grid
    assert all(u.port_deg % grid.port_step_deg == 0 for u in discrete.sequence.units)
    assert discrete.rows[1].error_alpha_rad == pytest.approx(0.26)  # 14.9 deg snaps to 0
    assert exact.rows[1].error_alpha_rad < 1e-9 and exact.warnings  # off-grid: said so


def _write(tmp_path: Path, name: str, text: str) -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


@pytest.mark.parametrize(
    ("name", "text", "message"),
    [
        ("t.csv", "a,alpha,d\n0,0,0\n", "header 'a,alpha,d': expected the columns a,alpha,d,theta"),
        ("t.csv", "a,alpha,d,theta,x\n0,0,0,0,0\n", "expected the columns a,alpha,d,theta"),
        ("t.csv", "a,alpha,d,theta\n0,nan,0,0\n", "row 1 alpha = 'nan': expected a finite number"),
        ("t.csv", "a,alpha,d,theta\n0,0,abc,0\n", "row 1 d = 'abc': expected a number"),
        ("t.csv", "a,alpha,d,theta\n0,0,0\n", "row 1 has 3 values: expected 4"),
        ("t.csv", "", "is empty"),
        ("t.csv", "a,alpha,d,theta\n", "has no rows"),
        (
            "t.yaml",
            "- {a: 0, alpha: 0, d: 0}\n",
            "row 1 has keys a, alpha, d: expected exactly a, alpha, d, theta",
        ),
        ("t.json", '{"a": 1}', "expected a list of rows"),
        (
            "t.json",
            '[{"a": 0, "alpha": 0, "d": 0, "theta": "pi"}]',
            "row 1 theta = 'pi': expected a number",
        ),
        ("t.json", "[1, 2", "is not valid JSON"),
        ("t.txt", "a,alpha,d,theta\n", "expected a .csv, .yaml, .yml or .json suffix"),
    ],
)
def test_bad_dh_files_are_rejected_clearly(
    tmp_path: Path, name: str, text: str, message: str
) -> None:
    with pytest.raises(
        DHError, match=message.replace("(", r"\(").replace(")", r"\)").replace(".", r"\.")
    ):
        load_dh(_write(tmp_path, name, text))


def test_more_rows_than_the_catalogue_can_build(tmp_path: Path) -> None:
    path = _write(tmp_path, "t.csv", "a,alpha,d,theta\n" + "0.2,0,0,0\n" * 7)
    with pytest.raises(DHError, match="7 rows: the catalogue can build at most 6 joints"):
        dh_to_sequence(load_dh(path))


def test_yaml_and_json_rows_equal_csv(tmp_path: Path) -> None:
    csv_t = load_dh(_write(tmp_path, "t.csv", "theta,a,alpha,d\n0.1,0.3,0.26,0\n0,0,0,0.075\n"))
    yaml_t = parse_dh(
        "rows:\n- {a: 0.3, alpha: 0.26, d: 0, theta: 0.1}\n- {a: 0, alpha: 0, d: 0.075, theta: 0}\n",
        "yaml",
    )
    json_t = parse_dh(
        '[{"a": 0.3, "alpha": 0.26, "d": 0, "theta": 0.1}, {"a": 0, "alpha": 0, "d": 0.075, "theta": 0}]',
        "json",
    )
    assert csv_t == yaml_t == json_t


def test_four_decimal_angles_are_read_as_the_whole_degrees_they_mean() -> None:
    """π/2 written 1.5708 rad is 90.0002°, just outside the pivot slot: read as 90° (it once
    cost a reversed joint and a 0.116 m d error in --continuous where discrete was exact)."""
    table = load_dh(Path(__file__).parents[2] / "examples" / "my_arm.csv")
    exact = dh_to_sequence(table, continuous=True)
    assert str(exact.sequence).startswith("H1-H3(pivot=90,port=45.0001")
    assert max(max(r.error_a_m, r.error_d_m) for r in exact.rows) < 1e-9
    assert max(r.error_alpha_rad for r in exact.rows) < 1e-5  # 1.5708 is not quite π/2
    assert not exact.rows[0].flipped_axes and not exact.rows[1].flipped_axes
