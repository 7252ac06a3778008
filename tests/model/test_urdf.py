"""URDF generation: loads in yourdfpy and pinocchio, agrees with the kinematics."""

from __future__ import annotations

import io
import math
import xml.etree.ElementTree as ET

import numpy as np
import pinocchio as pin
import pytest
import yourdfpy
from hypothesis import given
from hypothesis import strategies as st

from common.model.catalogue import default_catalogue
from common.model.kinematics import joint_axes, joint_placements, tool_placement
from common.model.robot import build_robot
from common.model.sequence import Sequence, Unit, parse_sequence
from common.model.urdf import link_names, sequence_to_urdf

PAPER = [
    "H3-L4",
    "H1-H4-L4",
    "H1-H4(pivot=90,port=30)-L4",
    "L1-L4-L1",
    "H4(pivot=75)-H3(pivot=-45)-L1",
    "H1-L3(pivot=90,port=45)-L1",
]


def _catalogue_mass(seq: Sequence) -> float:
    cat = default_catalogue()
    return sum(cat.part(part).mass_kg for _, part in link_names(seq, cat))


def _check_agreement(seq: Sequence, samples: int, seed: int) -> None:
    robot = build_robot(seq)
    urdf = yourdfpy.URDF.load(io.StringIO(robot.urdf), build_scene_graph=True, load_meshes=False)
    rng = np.random.default_rng(seed)
    lo, hi = robot.kinematics.lower_rad, robot.kinematics.upper_rad
    for q in rng.uniform(lo, hi, (samples, robot.nq)):
        pin.framesForwardKinematics(robot.model, robot.data, q)
        oMj = joint_placements(robot.kinematics, q)
        points, dirs = joint_axes(robot.kinematics, q)
        for i, jid in enumerate(robot.joint_frame_ids):
            oMi = robot.data.oMi[jid]
            np.testing.assert_allclose(oMi.homogeneous, oMj[i], atol=1e-9)
            np.testing.assert_allclose(oMi.rotation[:, 2], dirs[i], atol=1e-9)
            np.testing.assert_allclose(oMi.translation, points[i], atol=1e-9)
        expected_tool = tool_placement(robot.kinematics, q)
        np.testing.assert_allclose(
            robot.data.oMf[robot.tool_frame_id].homogeneous, expected_tool, atol=1e-9
        )
        urdf.update_cfg(q)
        np.testing.assert_allclose(
            urdf.get_transform("tool", "base_link"), expected_tool, atol=1e-9
        )
    # Parts fixed to the base merge into the universe body, which computeTotalMass leaves out.
    urdf_mass = sum(inertia.mass for inertia in robot.model.inertias)
    assert urdf_mass == pytest.approx(_catalogue_mass(seq), rel=1e-12)


@pytest.mark.parametrize("text", PAPER)
def test_paper_configurations_load_and_agree(text: str) -> None:
    _check_agreement(parse_sequence(text), samples=20, seed=7)


def test_structure_names_and_limits() -> None:
    seq = parse_sequence("H1-L3(pivot=90,port=45)-L1")
    root = ET.fromstring(sequence_to_urdf(seq, name="farm"))
    assert root.get("name") == "mod3_farm"
    links = [link.get("name") for link in root.iter("link")]
    assert links[0] == "base_link" and links[-1] == "tool"
    assert "j2_link" in links and "j1_link" not in links
    for link in root.iter("link"):
        if link.get("name") in ("base_link", "tool"):
            continue
        assert link.find("inertial") is not None, link.get("name")
        assert link.find("visual") is not None and link.find("collision") is not None
    revolute = [j for j in root.iter("joint") if j.get("type") == "revolute"]
    assert [j.get("name") for j in revolute] == ["joint_1", "joint_2", "joint_3"]
    h_limit = revolute[0].find("limit")
    assert h_limit is not None
    assert float(h_limit.get("velocity", "nan")) == pytest.approx(12.2 * 2 * math.pi / 60)
    assert float(h_limit.get("effort", "nan")) == 30.5
    assert float(h_limit.get("upper", "nan")) == pytest.approx(math.radians(170))
    assert "mesh" not in sequence_to_urdf(seq)


def test_bad_robot_name_is_named() -> None:
    with pytest.raises(ValueError, match="robot name 'a b'"):
        sequence_to_urdf(parse_sequence("H1-L1"), name="a b")


angles = st.sampled_from(
    [0.0, 15.0, 30.0, 45.0, 60.0, 90.0, -15.0, -30.0, -45.0, 120.0, 300.0, 22.5]
)


@st.composite
def valid_sequences(draw: st.DrawFn) -> Sequence:
    """Random valid sequences of 1 to 6 units: H* then L*, at most 3 of each."""
    n_h = draw(st.integers(0, 3))
    n_l = draw(st.integers(0, 3))
    if n_h + n_l == 0:
        n_h = 1
    if n_h + n_l >= 2:
        n_h, n_l = max(n_h, 1), max(n_l, 1)
    units = []
    for kind in "H" * n_h + "L" * n_l:
        k = draw(st.integers(1, 4))
        port = draw(angles) if k in (3, 4) else 0.0
        units.append(Unit(kind, k, draw(angles), port))
    return Sequence(tuple(units))


@given(valid_sequences())
def test_random_valid_sequences_load_agree_and_weigh_their_parts(seq: Sequence) -> None:
    from common.model.assembly import rule_violations

    assert rule_violations(seq) == []
    _check_agreement(seq, samples=3, seed=len(seq))
