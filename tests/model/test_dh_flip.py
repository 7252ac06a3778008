"""DH fidelity across the axis flip (issue 12 item 5): alpha and alpha +- 180 deg.

A DH table and the same table with some joint axes reversed (``flip_joints``) describe one
robot. ``dh_to_sequence`` must realize both, say which joints it reversed, and its joint map
``q_moirs = sign * q_dh + offset`` must put the sequence's axes on the table's lines at every
q, with the tool's z line too. Checked on seeded random valid arms, many."""

from __future__ import annotations

import math

import numpy as np
import pytest

from common.fabric.exceptions import DHError
from common.fabric.validation import validate
from common.model.assembly import check_assembly
from common.model.catalogue import default_catalogue
from common.model.dh import DHRow, DHTable, dh_axes, dh_base_frame, flip_joints
from common.model.dh_sequence import DHConversion, dh_to_sequence, sequence_to_dh
from common.model.kinematics import build_model, joint_axes, tool_placement
from common.model.sequence import Sequence, Unit
from moirs.commands.dh2seq import to_json

RAVEN = DHTable(
    (
        DHRow(0.0, math.radians(75), 0.0, 0.0),
        DHRow(0.0, math.radians(128), 0.0, 0.0),
        DHRow(0.0, 0.0, 0.0, 0.0),
    )
)
GRID = default_catalogue().twist_grid


def _in_slot(conv: DHConversion) -> bool:
    return all(GRID.pivot_min_deg <= u.pivot_deg <= GRID.pivot_max_deg for u in conv.sequence.units)


def test_raven_discrete_reverses_joint_3_and_comes_within_7_degrees() -> None:
    conv = dh_to_sequence(RAVEN)
    # Without the flip the 128 deg pivot clamps to 90: 38 deg off. Reversed it is 52 deg.
    assert conv.flipped_joints == (3,)
    assert math.degrees(conv.max_errors()[1]) == pytest.approx(7.0, abs=1e-6)
    assert conv.rows[1].flipped_axes == (3,) and conv.rows[0].flipped_axes == ()
    assert _in_slot(conv) and abs(conv.sequence.units[2].pivot_deg) == 45
    assert [j.sign for j in conv.joints] == [1, 1, -1]
    # The tool's z stays on the table's line but faces the other way: reported, not hidden.
    assert conv.rows[2].error_alpha_rad == pytest.approx(math.pi)
    assert any("faces the other way" in w for w in conv.warnings)


def test_raven_continuous_prefers_the_in_slot_equivalent() -> None:
    conv = dh_to_sequence(RAVEN, continuous=True)
    assert conv.flipped_joints == (3,) and _in_slot(conv)
    assert conv.max_errors()[1] < 1e-9
    assert not any("outside the slot" in w for w in conv.warnings)
    assert abs(conv.sequence.units[2].pivot_deg) == pytest.approx(52)


def test_flip_is_reported_in_json_with_the_mapping_and_the_schema_holds() -> None:
    conv = dh_to_sequence(RAVEN)
    doc = to_json(conv)
    validate("dh2seq", doc)
    assert doc["flipped_joints"] == [3] and doc["rows"][1]["flipped_axes"] == [3]
    third = doc["joint_map"][2]
    assert third["sign"] == -1
    # The limits in the table's q are the sequence's own limits, mapped.
    lo, hi = third["dh_limits_rad"]
    kin = build_model(conv.sequence)
    ends = sorted(-(x - third["offset_rad"]) for x in (kin.lower_rad[2], kin.upper_rad[2]))
    assert (lo, hi) == pytest.approx(ends)
    q_dh = np.array([0.3, -0.4, 0.5])
    assert conv.dh_q(conv.moirs_q(q_dh)) == pytest.approx(q_dh)


def _random_valid_arm(rng: np.random.Generator) -> Sequence:
    """A valid arm in the form the paper's rules produce, twists on the hardware grid."""
    n = int(rng.integers(2, 7))
    heavy = min(3, n - 1)
    kinds = ["H"] * heavy + ["L"] * (n - heavy)
    link = rng.random(n) < 0.5
    ip2 = rng.random(n) < 0.5
    pivots_on_grid = [p for p in range(-45, 91, 15) if p != 0]
    units = []
    for i in range(n):
        pivot = 0.0
        if i > 0 and not link[i - 1]:
            # No link and no twist stacks axes: only on Ip1 are they then one line (a = 0).
            zero_ok = not ip2[i]
            pivot = float(rng.choice(pivots_on_grid + ([0] * 3 if zero_ok else [])))
        port = float(rng.choice([0, 30, -60, 90, 150, 180, -120])) if link[i] else 0.0
        k = (4 if ip2[i] else 3) if link[i] else (2 if ip2[i] else 1)
        units.append(Unit(kinds[i], k, pivot_deg=pivot, port_deg=port))
    seq = Sequence(tuple(units))
    check_assembly(seq)  # valid: the assembly rules accept it
    return seq


def _in_frame(frame: np.ndarray, points: np.ndarray, dirs: np.ndarray) -> tuple:
    inv = np.linalg.inv(frame)
    return points @ inv[:3, :3].T + inv[:3, 3], dirs @ inv[:3, :3].T


def _assert_realizes(conv: DHConversion, table: DHTable, rng: np.random.Generator) -> None:
    """The sequence at moirs_q(q_dh) has the table's joint lines and tool z line, at any q."""
    kin = build_model(conv.sequence)
    signs = np.array([j.sign for j in conv.joints])
    tool_same_way = conv.rows[-1].error_alpha_rad < 1e-6
    for q_dh in rng.uniform(-2.5, 2.5, (4, len(table))):
        p_dh, d_dh, tool_dh = dh_axes(table, q_dh)
        q_m = conv.moirs_q(q_dh)
        p_m, d_m = joint_axes(kin, q_m)
        tool_m = tool_placement(kin, q_m)
        f_dh, f_m = dh_base_frame(p_dh, d_dh), dh_base_frame(p_m, d_m)
        # Each robot in its own DH frame 0: the frame its table is measured from.
        points_dh, dirs_dh = _in_frame(
            f_dh, np.vstack([p_dh, tool_dh[:3, 3]]), np.vstack([d_dh, tool_dh[:3, 2]])
        )
        points_m, dirs_m = _in_frame(
            f_m, np.vstack([p_m, tool_m[:3, 3]]), np.vstack([d_m, tool_m[:3, 2]])
        )
        expected = np.append(signs, 1 if tool_same_way else -1)
        assert dirs_m == pytest.approx(dirs_dh * expected[:, None], abs=1e-7)
        # Same lines: the offset between points lies along the direction.
        gap = points_m - points_dh
        assert np.linalg.norm(np.cross(gap, dirs_dh), axis=1) == pytest.approx(0, abs=1e-7)


@pytest.mark.parametrize("continuous", [True, False])
def test_round_trip_sequence_dh_sequence_keeps_lines_and_tool_over_random_arms(
    continuous: bool,
) -> None:
    rng = np.random.default_rng(12 + continuous)
    for _ in range(60):
        seq = _random_valid_arm(rng)
        table = sequence_to_dh(seq)
        conv = dh_to_sequence(table, continuous=continuous)
        assert max(conv.max_errors(include_tool=True)) < 1e-7, (seq, conv.text)
        assert conv.flipped_joints == ()  # exact without reversing: fewer reversals win ties
        _assert_realizes(conv, table, rng)


def test_a_table_with_reversed_axes_is_realized_exactly_and_mapped() -> None:
    """The same arms, written with random joints reversed: alpha +- pi, -d, -theta. The
    search must reverse them back (or find an equal arm) and map q accordingly."""
    rng = np.random.default_rng(5)
    flipped_seen = 0
    for _ in range(60):
        seq = _random_valid_arm(rng)
        n = len(seq.units)
        flips = [k for k in range(2, n + 1) if rng.random() < 0.5]
        table = flip_joints(sequence_to_dh(seq), flips)
        for continuous in (False, True):
            conv = dh_to_sequence(table, continuous=continuous)
            assert max(conv.max_errors(include_tool=True)) < 1e-7, (seq, flips, conv.text)
            assert _in_slot(conv)
            _assert_realizes(conv, table, rng)
        flipped_seen += bool(conv.flipped_joints)
    assert flipped_seen > 20  # the sweep really exercised reversed joints


def test_flip_joints_is_an_involution_and_refuses_joint_1() -> None:
    rng = np.random.default_rng(3)
    table = DHTable(tuple(DHRow(*rng.uniform(-1, 1, 4)) for _ in range(5)))
    twice = flip_joints(flip_joints(table, [2, 4]), [4, 2])
    assert twice.as_array() == pytest.approx(table.as_array(), abs=1e-12)
    once = flip_joints(table, [3])
    assert (
        once.rows[2].d_m == -table.rows[2].d_m
        and once.rows[2].theta_rad == -table.rows[2].theta_rad
    )
    assert abs(math.remainder(once.rows[1].alpha_rad - table.rows[1].alpha_rad, 2 * math.pi)) == (
        pytest.approx(math.pi)
    )
    # Same tool frame at the mirrored q: the flip changes how the table is written, not the robot.
    q = rng.uniform(-2, 2, 5)
    assert dh_axes(once, q * [1, 1, -1, 1, 1])[2] == pytest.approx(dh_axes(table, q)[2], abs=1e-12)
    with pytest.raises(DHError, match="joint 1: expected a joint from 2 to 5 to flip"):
        flip_joints(table, [1])
