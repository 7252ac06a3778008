"""Assembly-time self-clearance and the rest pose (issue 12, items 1 and 2).

The five arms of issue 12, each of which could not move from q = 0, are regression cases.
Every rest pose is re-checked here independently of :mod:`common.model.algorithm.clearance`: all
geometry pairs of pinocchio's collision model on different bodies, minus what the SRDF
disables (read back through pinocchio), with coal's distances.
"""

from __future__ import annotations

import dataclasses
import json
import math
import re

import numpy as np
import pinocchio as pin
import pytest

from common.fabric.validation import validate
from common.model.algorithm.clearance import (
    REST_MARGIN_M,
    SelfChecker,
    SelfCollisionError,
    power_up,
)
from common.model.model import build_complete_model
from common.model.robot import build_robot
from common.model.sequence import parse_sequence
from common.model.srdf import collision_matrix, collision_model_from_srdf
from tests.conftest import run_moirs

# Issue 12's five arms: what q = 0 is, and the pair named first.
ISSUE_ARMS = {
    "H1-H4(pivot=90)-L4(port=30)": (
        "padding",
        "module 1's output casing is 3.3 mm from module 2's link, inside the 5 mm padding",
    ),
    "H4-H3(port=270)-H1-L4(pivot=90,port=180)-L1(pivot=30)-L1": (
        "contact",
        "module 2's link passes 31 mm into module 5's input casing",
    ),
    "H1-H1(pivot=60)-H2(pivot=90)-L4(pivot=90,port=30)-L1(pivot=75)-L3(pivot=75,port=60)": (
        "contact",
        "module 3's twist unit passes 0.3 mm into module 4's link",
    ),
    "H1-H1(pivot=30)-H2(pivot=90)-L4(pivot=30)-L4": (
        "contact",
        "module 1's actuator passes 11 mm into module 4's link",
    ),
    "H4(port=30)-H1(pivot=-45)-H1(pivot=60)-L1(pivot=60)-L3(pivot=90,port=90)": (
        "contact",
        "module 3's actuator passes 37 mm into module 5's link",
    ),
}
CLEAR_ARM = "H1-L3(pivot=90,port=45)-L1"


def independent_min_distance(robot, srdf: str, q: np.ndarray) -> float:  # type: ignore[no-untyped-def]
    """Smallest distance over the planner's pairs, without common.model.algorithm.clearance."""
    geometry = collision_model_from_srdf(robot, srdf)
    objects = geometry.geometryObjects
    keep = [
        p
        for p in geometry.collisionPairs
        if objects[p.first].parentJoint != objects[p.second].parentJoint
    ]
    geometry.removeAllCollisionPairs()
    for p in keep:
        geometry.addCollisionPair(p)
    data = pin.GeometryData(geometry)
    pin.computeDistances(robot.model, robot.model.createData(), geometry, data, q)
    return min((r.min_distance for r in data.distanceResults), default=math.inf)


@pytest.mark.parametrize("text", list(ISSUE_ARMS))
def test_issue_arms_report_the_parts_and_power_up_clear(text: str) -> None:
    state, first = ISSUE_ARMS[text]
    model = build_complete_model(parse_sequence(text))
    info = model.info["clearance"]
    assert info["state"] == state
    assert info["pairs"][0]["message"] == first
    assert info["message"].startswith(f"at q = 0, {first}")
    # The depth is the geometry's: the first pair's distance matches the words.
    number = float(re.search(r"(\d+(?:\.\d+)?) mm", first).group(1))  # type: ignore[union-attr]
    assert abs(abs(info["pairs"][0]["distance_m"]) * 1e3 - number) < 0.51
    assert any(w.startswith("at q = 0, module") for w in model.info["warnings"])
    # q = 0 is not clear, so the arm powers up at the rest pose: near zero and clear.
    rest = np.array(info["rest_pose_rad"])
    assert info["power_up_rad"] == info["rest_pose_rad"]
    assert np.abs(rest).max() < math.radians(90) and np.any(rest != 0)
    distance = independent_min_distance(model.robot, model.srdf, rest)
    assert distance >= model.collision_matrix.padding_m + REST_MARGIN_M - 1e-9
    assert distance == pytest.approx(info["rest_distance_m"], abs=1e-6)
    assert independent_min_distance(model.robot, model.srdf, np.zeros(model.robot.nq)) < 0.005
    # The SRDF carries it as the named state "rest", as pinocchio reads it.
    pin.loadReferenceConfigurationsFromXML(model.robot.model, model.srdf, False)
    np.testing.assert_array_equal(model.robot.model.referenceConfigurations["rest"], rest)
    validate("model_info_full", json.loads(json.dumps(dict(model.info))))


def test_a_clear_arm_powers_up_at_zero_with_no_rest_pose() -> None:
    model = build_complete_model(parse_sequence(CLEAR_ARM))
    info = model.info["clearance"]
    assert info["state"] == "clear" and info["pairs"] == []
    assert info["rest_pose_rad"] is None and info["power_up_rad"] == [0.0, 0.0, 0.0]
    assert info["distance_m"] >= 0.005
    assert info["distance_m"] == pytest.approx(
        independent_min_distance(model.robot, model.srdf, np.zeros(3)), abs=1e-12
    )
    assert 'name="rest"' not in model.srdf


def test_rest_pose_is_deterministic() -> None:
    text = "H1-H1(pivot=30)-H2(pivot=90)-L4(pivot=30)-L4"
    robot = build_robot(parse_sequence(text))
    matrix = collision_matrix(robot)
    first, again = power_up(robot, matrix), power_up(build_robot(parse_sequence(text)), matrix)
    assert first.q_rad == again.q_rad and first.rest is not None


def test_gradients_agree_with_finite_differences() -> None:
    robot = build_robot(
        parse_sequence("H4(port=30)-H1(pivot=-45)-H1(pivot=60)-L1(pivot=60)-L3(pivot=90,port=90)")
    )
    checker = SelfChecker(robot, collision_matrix(robot))
    q = np.array([0.1, 0.2, -0.1, 0.05, 0.1])
    d = checker.distances(q)
    rows = np.argsort(d)[:4]
    grad = checker.gradients(q, rows)
    h = 1e-4  # coal's penetration depths (EPA) are noisy at finer steps
    for j in range(robot.nq):
        step = np.zeros(robot.nq)
        step[j] = h
        fd = (checker.distances(q + step)[rows] - checker.distances(q - step)[rows]) / (2 * h)
        np.testing.assert_allclose(grad[:, j], fd, atol=5e-3)


def test_an_arm_with_no_collision_free_pose_is_refused_naming_the_parts() -> None:
    # The stator sits on its output casing in every pose; checking that pair (which the
    # SRDF rightly disables) leaves no pose free, whatever the search tries.
    robot = build_robot(parse_sequence("H1-H4(pivot=90)-L4"))
    matrix = collision_matrix(robot)
    jammed = dataclasses.replace(
        matrix, enabled=(*matrix.enabled, ("j2_actuator", "j2_casing_out"))
    )
    with pytest.raises(SelfCollisionError) as caught:
        power_up(robot, jammed)
    message = str(caught.value)
    assert message.startswith("H1-H4(pivot=90)-L4: refused at assembly")
    assert "module 2's actuator touches module 2's output casing" in message
    assert caught.value.clearance.state == "contact"


def test_moirs_info_reports_clearance_and_rest_pose() -> None:
    text = "H4(port=30)-H1(pivot=-45)-H1(pivot=60)-L1(pivot=60)-L3(pivot=90,port=90)"
    result = run_moirs("info", text)
    assert result.returncode == 0, result.stderr
    assert "self-clearance at q = 0: -37.3 mm (contact; padding 5 mm)" in result.stdout
    assert "module 3's actuator passes 37 mm into module 5's link" in result.stdout
    assert re.search(
        r"^rest pose: \[[-\d., ]+\] deg, self-clearance \d+\.\d mm$", result.stdout, re.M
    )
    doc = json.loads(run_moirs("info", text, "--json").stdout)
    assert doc["clearance"]["state"] == "contact" and doc["clearance"]["rest_pose_rad"]


def test_the_simulated_arm_powers_up_at_the_rest_pose_unless_told_otherwise() -> None:
    import can

    from simulator.chain import SimChain
    from simulator.twin import ArmTwin

    text = "H4(port=30)-H1(pivot=-45)-H1(pivot=60)-L1(pivot=60)-L3(pivot=90,port=90)"
    rest = build_complete_model(parse_sequence(text)).info["clearance"]["rest_pose_rad"]
    for start, expected in ((None, rest), ((0.1, 0.2, 0.3, 0.4, 0.5), [0.1, 0.2, 0.3, 0.4, 0.5])):
        twin = ArmTwin(start_q=start)
        bus = can.Bus(interface="virtual", channel=f"clearance-{start is None}")
        with SimChain(bus, text, drive_factory=twin.drive_factory) as chain:
            twin.bind(chain)
            assert twin.state is not None
            np.testing.assert_allclose(twin.state.q, expected, atol=1e-12)
            assert twin.power_ups == [(text, tuple(expected))]
    bus = can.Bus(interface="virtual", channel="clearance-bad-start")
    with (
        SimChain(bus, text) as chain,
        pytest.raises(ValueError, match=r"has 2 joint\(s\): expected 5"),
    ):
        ArmTwin(start_q=(0.0, 0.0)).bind(chain)


def test_moirs_sim_start_is_checked_before_anything_comes_up() -> None:
    result = run_moirs("sim", "--sequence", "H1-L1", "--start", "10,20,30", "--deg")
    assert result.returncode == 2
    assert "--start has 3 angle(s): expected 2, one per joint of H1-L1" in result.stderr
    result = run_moirs("sim", "--sequence", "H1-L1", "--start", "0,3.5")
    assert result.returncode == 2 and "--start joint 2 = 3.5000 rad" in result.stderr


def test_a_module_plugged_on_a_running_arm_comes_up_clear_beside_the_joints_that_stay() -> None:
    import time

    import can

    from simulator.chain import SimChain
    from simulator.twin import ArmTwin

    before = "H4(port=30)-H1(pivot=-45)-H1(pivot=60)-L1(pivot=60)"
    after = before + "-L3(pivot=90,port=90)"  # at q = 0: 37 mm into module 3's actuator
    twin = ArmTwin()
    bus = can.Bus(interface="virtual", channel="clearance-plug")
    with SimChain(bus, before, drive_factory=twin.drive_factory) as chain:
        twin.bind(chain)
        with twin:
            chain.plug("L3(pivot=90,port=90)")
            deadline = time.monotonic() + 30
            while len(twin.power_ups) < 2 and time.monotonic() < deadline:
                time.sleep(0.02)
    assert twin.power_ups[0] == (before, (0.0, 0.0, 0.0, 0.0))  # clear at q = 0
    sequence, q = twin.power_ups[1]
    assert sequence == after
    model = build_complete_model(parse_sequence(after))
    distance = independent_min_distance(model.robot, model.srdf, np.array(q))
    assert distance >= model.collision_matrix.padding_m + REST_MARGIN_M - 1e-9
    # Near the pose it was plugged at (the stayed joints at 0, the new one at 0), not anywhere.
    assert np.abs(q).max() < math.radians(45)
