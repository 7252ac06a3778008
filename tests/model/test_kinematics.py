"""Kinematics of the paper's configurations, asserted from eqs. 4-6 by hand.

For consecutive units i, i+1 in joint frame i (axis z through the origin), unit
i's output is Trans(x23,0,0) RotX(port) and unit i+1's pivot sits at
(x01', 0, z01') in it. So axis i+1 has direction RotX(port) (sin β, 0, cos β),
with β unit i+1's pivot, and:

* port = 0, β = 0:  parallel, common normal |x23 + x01'|;
* port = 0, β ≠ 0:  both axes lie in the plane y = 0, so they intersect at |β|;
* port ≠ 0, β = 0:  skew at |port|, common normal |x23 + x01'|.

These closed forms are independent of the code under test. The relation of two
consecutive axes does not depend on q, so each is checked at random q too.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from common.model.kinematics import (
    axis_relation,
    build_model,
    joint_axes,
    joint_placements,
    tool_placement,
    unit_transform,
)
from common.model.sequence import parse_sequence

X23 = 0.22
X01_IP2 = -0.0297

CASES: dict[str, list[tuple[str, float, float]]] = {
    # (kind, angle between axes i and i+1 in degrees, common normal in m)
    "H3-L4": [("parallel", 0, X23 + X01_IP2)],
    "H1-H4-L4": [("parallel", 0, -X01_IP2), ("parallel", 0, X23 + X01_IP2)],
    "H1-H4(pivot=90)-L4": [("intersecting", 90, 0), ("parallel", 0, X23 + X01_IP2)],
    "H1-H4(pivot=90,port=30)-L4": [("intersecting", 90, 0), ("skew", 30, X23 + X01_IP2)],
    "L1-L4-L1": [("parallel", 0, -X01_IP2), ("parallel", 0, X23)],
    "L1-L4(pivot=90)-L1(pivot=90)": [("intersecting", 90, 0), ("intersecting", 90, 0)],
    "H4(pivot=75)-H3(pivot=-45)-L1": [("intersecting", 45, 0), ("parallel", 0, X23)],
    "H1-L3(pivot=90,port=45)-L1": [("intersecting", 90, 0), ("skew", 45, X23)],
}


@pytest.mark.parametrize("text", list(CASES))
def test_consecutive_axes_match_the_equations(text: str) -> None:
    model = build_model(parse_sequence(text))
    rng = np.random.default_rng(1)
    for q in [np.zeros(model.nq), *rng.uniform(-math.pi, math.pi, (5, model.nq))]:
        points, dirs = joint_axes(model, q)
        for i, (kind, angle, distance) in enumerate(CASES[text]):
            rel = axis_relation(points[i], dirs[i], points[i + 1], dirs[i + 1])
            assert rel.kind == kind, (text, i, rel)
            assert rel.angle_deg == pytest.approx(angle, abs=1e-9)
            assert rel.distance_m == pytest.approx(abs(distance), abs=1e-12)


def test_first_pivot_tilts_the_first_axis_from_the_base() -> None:
    model = build_model(parse_sequence("H4(pivot=75)-H3(pivot=-45)-L1"))
    _, dirs = joint_axes(model, np.zeros(3))
    assert math.degrees(math.acos(dirs[0] @ [0, 0, 1])) == pytest.approx(75)


def test_planar_arm_tool_position_by_hand() -> None:
    # H3-L4 at q = (0, 0): every frame keeps the base orientation.
    model = build_model(parse_sequence("H3-L4"))
    tool = tool_placement(model, [0, 0])
    x = 0 + X23 + X01_IP2 + X23
    z = 0.074 + 0.073 + 0.075 + 0.073
    np.testing.assert_allclose(tool[:3, 3], [x, 0, z], atol=1e-15)
    np.testing.assert_allclose(tool[:3, :3], np.eye(3), atol=1e-15)
    # Turning joint 1 by 90° swings the whole planar arm into +y.
    tool = tool_placement(model, [math.pi / 2, 0])
    np.testing.assert_allclose(tool[:3, 3], [0, x, z], atol=1e-15)


def test_joint_frames_follow_eq5() -> None:
    model = build_model(parse_sequence("H1-L1"))
    oMj = joint_placements(model, [0.3, -0.2])
    np.testing.assert_allclose(oMj[0][:3, 3], [0, 0, 0.074 + 0.073])
    c, s = math.cos(0.3), math.sin(0.3)
    np.testing.assert_allclose(oMj[0][:3, :3], [[c, -s, 0], [s, c, 0], [0, 0, 1]], atol=1e-15)


def test_model_is_immutable() -> None:
    model = build_model(parse_sequence("H1-L1"))
    with pytest.raises(ValueError):
        model.upper_rad[0] = 0.0
    with pytest.raises(AttributeError):
        model.joint_names = ()  # type: ignore[misc]


def test_wrong_q_size_is_named() -> None:
    model = build_model(parse_sequence("H1-L1"))
    with pytest.raises(ValueError, match="q has 3 values: expected 2"):
        joint_placements(model, [0, 0, 0])


def test_limits_come_from_the_catalogue() -> None:
    model = build_model(parse_sequence("H1-L1"))
    np.testing.assert_allclose(
        model.velocity_limit_rad_s, [12.2 * 2 * math.pi / 60, 20.3 * 2 * math.pi / 60]
    )
    np.testing.assert_allclose(model.effort_limit_nm, [30.5, 6.8])


def test_eq3_the_chain_is_the_product_of_the_unit_transforms() -> None:
    model = build_model(parse_sequence("H1-H4(pivot=90,port=30)-L3(pivot=-45,port=60)-L2"))
    q = np.random.default_rng(5).uniform(-math.pi, math.pi, model.nq)
    product = np.eye(4)
    for unit, qi in zip(model.units, q, strict=True):
        product = product @ unit_transform(unit, qi)
    np.testing.assert_allclose(product, tool_placement(model, q), atol=1e-14)
    # A^1 of eq. 7 at q = 0 by hand: H1 has no link, so it is Trans(0, 0, z01 + z12).
    np.testing.assert_allclose(
        unit_transform(model.units[0], 0.0)[:3, 3], [0, 0, 0.147], atol=1e-15
    )
