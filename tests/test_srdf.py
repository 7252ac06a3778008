"""The SRDF: MoveIt-style collision matrix, checked independently, loaded by pinocchio."""

from __future__ import annotations

import xml.etree.ElementTree as ET

import numpy as np
import pinocchio as pin
import pytest

from common.model.robot import build_robot
from common.model.sequence import parse_sequence
from common.model.srdf import (
    build_srdf,
    collision_matrix,
    collision_model_from_srdf,
    sample_configurations,
)

# Arms whose links really do meet somewhere in the joint space, and one that never folds.
FOLDING = [
    "H3(port=90)-H3(port=90)-L3",
    "H2(pivot=90)-H4(pivot=-45)-L4(pivot=-45,port=90)-L2(pivot=90)",
]
STRAIGHT = "H1-H4-H4-L1-L4-L2"


def _link_pairs_in_collision(robot, samples: int, seed: int) -> set[frozenset[str]]:
    """Brute force, independent of common.model.srdf: every geometry pair, pinocchio + coal."""
    geometry = pin.GeometryModel(robot.collision_model)
    geometry.addAllCollisionPairs()
    data = pin.GeometryData(geometry)
    frames, objects = robot.model.frames, geometry.geometryObjects
    names = [
        frozenset(
            (frames[objects[p.first].parentFrame].name, frames[objects[p.second].parentFrame].name)
        )
        for p in geometry.collisionPairs
    ]
    hit: set[frozenset[str]] = set()
    for q in sample_configurations(robot.model, samples, seed):
        pin.computeCollisions(robot.model, robot.data, geometry, data, q, False)
        hit.update(names[k] for k, r in enumerate(data.collisionResults) if r.isCollision())
    return hit


@pytest.mark.parametrize("text", [*FOLDING, STRAIGHT])
def test_never_disabled_pairs_never_collide_in_a_fresh_sample(text: str) -> None:
    robot = build_robot(parse_sequence(text))
    matrix = collision_matrix(robot)  # seed 0
    never = {frozenset((p.link1, p.link2)) for p in matrix.disabled if p.reason == "Never"}
    hit = _link_pairs_in_collision(robot, samples=1000, seed=20261212)
    assert never and not (never & hit)
    enabled = {frozenset(p) for p in matrix.enabled}
    others = {frozenset((p.link1, p.link2)) for p in matrix.disabled if p.reason != "Never"}
    assert hit <= enabled | others
    if text in FOLDING:  # the check has something to find
        assert hit & enabled


def test_reasons_adjacent_and_always() -> None:
    robot = build_robot(parse_sequence(STRAIGHT))
    matrix = collision_matrix(robot)
    by_pair = {frozenset((p.link1, p.link2)): p.reason for p in matrix.disabled}
    # Joined by joints (fixed or revolute) in the URDF: adjacent.
    for i in range(1, 7):
        assert by_pair[frozenset((f"j{i}_twist", f"j{i}_casing_in"))] == "Adjacent"
        assert by_pair[frozenset((f"j{i}_casing_in", f"j{i}_casing_out"))] == "Adjacent"
        # The stator sits on the output casing in every pose.
        assert by_pair[frozenset((f"j{i}_actuator", f"j{i}_casing_out"))] == "Always"
    assert by_pair[frozenset(("j1_casing_out", "j2_twist"))] == "Adjacent"
    assert matrix.samples == 2000 and matrix.reasons()["Never"] > 100


def test_srdf_loads_through_pinocchio_and_removes_exactly_the_disabled_pairs() -> None:
    robot = build_robot(parse_sequence(FOLDING[0]))
    srdf, matrix = build_srdf(robot)
    root = ET.fromstring(srdf)
    assert root.find("group").get("name") == "arm"
    chain = root.find("group/chain")
    assert (chain.get("base_link"), chain.get("tip_link")) == ("base_link", "tool")
    geometry = collision_model_from_srdf(robot, srdf)
    frames, objects = robot.model.frames, geometry.geometryObjects
    remaining = {
        frozenset(
            (frames[objects[p.first].parentFrame].name, frames[objects[p.second].parentFrame].name)
        )
        for p in geometry.collisionPairs
    }
    assert remaining == {frozenset(p) for p in matrix.enabled}
    pin.loadReferenceConfigurationsFromXML(robot.model, srdf, False)
    assert np.array_equal(robot.model.referenceConfigurations["home"], np.zeros(robot.nq))


def test_sampling_is_deterministic_and_seeded() -> None:
    robot = build_robot(parse_sequence(FOLDING[1]))
    assert build_srdf(robot)[0] == build_srdf(robot)[0]
    q1 = sample_configurations(robot.model, 50, 1)
    assert np.array_equal(q1, sample_configurations(robot.model, 50, 1))
    assert not np.array_equal(q1, sample_configurations(robot.model, 50, 2))
    assert np.all(q1 <= robot.model.upperPositionLimit) and np.all(
        q1 >= robot.model.lowerPositionLimit
    )


def test_bad_sample_count_is_rejected() -> None:
    robot = build_robot(parse_sequence("H3-L4"))
    with pytest.raises(ValueError, match="samples=0"):
        collision_matrix(robot, samples=0)
