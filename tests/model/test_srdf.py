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


def _construction_pairs(urdf: str) -> set[frozenset[str]]:
    """Link pairs that meet on the hardware: joined by a URDF joint (a twist unit on the
    output before it, a link in its port, the casings on either side of the bearing), or
    hung on one parent (the stator and the output casing on the input casing)."""
    parent = {
        j.find("child").get("link"): j.find("parent").get("link")
        for j in ET.fromstring(urdf).findall("joint")
    }
    pairs = {frozenset((c, p)) for c, p in parent.items()}
    pairs |= {
        frozenset((a, b))
        for a, pa in parent.items()
        for b, pb in parent.items()
        if a != b and pa == pb
    }
    return {p for p in pairs if not p & {"base_link", "tool"}}


def test_parts_that_meet_by_construction_never_overlap_unless_the_srdf_says_why() -> None:
    """Issue 12 item 4, over seeded random valid arms (2-6 units, on-grid twists).

    Every pair that meets on the hardware either keeps its primitives apart (they may touch)
    in every pose sampled, or is disabled in the SRDF as ``Adjacent`` (mounted on each
    other). No pair the planner checks touches in every sample, as a construction contact
    left enabled would."""
    from common.model.assembly import random_sequence

    rng = np.random.default_rng(20261217)
    overlapping_roles: set[tuple[str, str]] = set()
    for _ in range(30):
        robot = build_robot(random_sequence(rng, (2, 6)))
        matrix = collision_matrix(robot)
        reason = {frozenset((p.link1, p.link2)): p.reason for p in matrix.disabled}
        construction = _construction_pairs(robot.urdf)
        geometry = pin.GeometryModel(robot.collision_model)
        objects, frames = geometry.geometryObjects, robot.model.frames
        link = [frames[o.parentFrame].name for o in objects]
        checked = {frozenset(p) for p in matrix.enabled}
        watched = []
        for a in range(len(objects)):
            for b in range(a + 1, len(objects)):
                pair = frozenset((link[a], link[b]))
                if pair in construction or (
                    pair in checked and objects[a].parentJoint != objects[b].parentJoint
                ):
                    geometry.addCollisionPair(pin.CollisionPair(a, b))
                    watched.append(pair)
        data = pin.GeometryData(geometry)
        q = sample_configurations(robot.model, 100, seed=7)
        q[0] = 0.0
        d = np.empty((len(q), len(watched)))
        for s, qs in enumerate(q):
            pin.computeDistances(robot.model, robot.data, geometry, data, qs)
            d[s] = [r.min_distance for r in data.distanceResults]
        for k, pair in enumerate(watched):
            if pair in construction and d[:, k].min() < -1e-6:
                assert reason.get(pair) == "Adjacent", (robot.sequence, sorted(pair), d[:, k].min())
                overlapping_roles.add(tuple(sorted(n.split("_", 1)[1] for n in pair)))
            if pair in checked:
                assert pair not in construction, sorted(pair)
                assert d[:, k].max() > 1e-4, (robot.sequence, sorted(pair))
    # What overlaps is the next twist unit's base plate in the end of the link it is bolted
    # to: one rigid body, so no motion changes it, and the SRDF says so.
    assert overlapping_roles == {("link", "twist")}


# Fingerprints of the collision matrix (disabled pairs with reasons, enabled pairs) as the
# per-pair implementation of commit 3cb8028 computed it. The batched filters that replaced it
# (issue 13) must give the same matrix, pair for pair.
MATRIX_BEFORE_BATCHING = {
    "H1-H4(pivot=90)-H4(port=90)-L1-L4(port=90)-L2": "8c11d97a79a50a81",
    "H3(port=90)-H3(port=90)-L3": "be50314de0f71337",
    "H3(pivot=75,port=240)-H1(pivot=15)-L1(pivot=-45)-L2(pivot=30)-L4(pivot=15,port=90)": "e08646dda0bf713c",
    "H4(pivot=-15,port=90)-H4(pivot=75,port=150)-L3(pivot=-15,port=90)": "9fda887711bcf4d4",
    "H3(pivot=-30,port=270)-H4(pivot=-45,port=120)-H2(pivot=60)-L1(pivot=-15)-L2(pivot=15)-L2(pivot=30)": "d825743f61476918",
    "H1(pivot=45)-L3(pivot=30,port=180)": "9e56a4d6edfda531",
    "H2(pivot=90)-H3(pivot=90,port=120)-L2(pivot=-30)-L1(pivot=60)": "425f42ea9bc31c0c",
    "H3(pivot=-45,port=150)-H3(port=240)-L2(pivot=-30)-L2(pivot=90)-L2(pivot=-15)": "737ca337b12c10bc",
}


@pytest.mark.parametrize("text", list(MATRIX_BEFORE_BATCHING))
def test_batched_filters_keep_the_matrix_identical(text: str) -> None:
    import hashlib

    m = collision_matrix(build_robot(parse_sequence(text)))
    fingerprint = "\n".join(f"{p.link1} {p.link2} {p.reason}" for p in m.disabled)
    fingerprint += "|" + " ".join(f"{a}-{b}" for a, b in m.enabled)
    assert hashlib.sha256(fingerprint.encode()).hexdigest()[:16] == MATRIX_BEFORE_BATCHING[text]


@pytest.mark.parametrize("text", [FOLDING[0], "H1-H4(pivot=90)-H4(port=90)-L1-L4(port=90)-L2"])
def test_link_sphere_filter_equals_the_full_test_where_it_is_looked_at(text: str) -> None:
    """Issue 23: the filter skips the samples of a link's body-mates past the home pose (they
    never move relative to it); every other entry must equal the full sphere test, bit for bit."""
    from common.model.algorithm.dynamics import batch_joint_placements
    from common.model.srdf import _near_mask, _place

    robot = build_robot(parse_sequence(text))
    model, objects = robot.model, robot.collision_model.geometryObjects
    q = sample_configurations(model, 300, 3)
    rot, pos = batch_joint_placements(model, q)
    centre = np.array([o.placement.translation for o in objects])
    radius = np.array([0.01 + 0.02 * (k % 3) for k in range(len(objects))])
    body = np.array([o.parentJoint for o in objects], dtype=np.int64)
    rows = _place(rot, pos, body, centre)
    bodies = [int(b) for b in body]
    for i in range(len(objects)):
        mask = _near_mask(rows, radius, 0.005, i, bodies)
        for j in range(i + 1, len(objects)):
            diff = rows[j] - rows[i]
            reach = radius[j] + radius[i] + 0.005
            full = (diff * diff).sum(axis=0) < reach * reach
            if bodies[j] == bodies[i]:
                assert mask[j - i - 1, 0] == full[0] and not mask[j - i - 1, 1:].any()
            else:
                assert np.array_equal(mask[j - i - 1], full)
