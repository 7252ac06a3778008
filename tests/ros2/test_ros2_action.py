"""FollowJointTrajectory on rmw_zenoh against pyzeros (services) and zenoh-ros2-sdk (topics).

pyzeros is an rmw_zenoh implementation no one here wrote: its service client calls the
action's ``send_goal``, ``get_result`` and ``cancel_goal`` with types that ros2-pyterfaces
hashes and serializes (``tests/ros2_pyterfaces_types.py``); zenoh-ros2-sdk, another one, reads
``feedback`` and ``status`` from the ``.msg`` files the bridge ships.
"""

from __future__ import annotations

import asyncio
import os
import uuid
from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import pytest

from tests.warm_codecs import CACHE_DIR as CYDR_CACHE_DIR

# pyzeros's CDR library (cydr) compiles its codecs on first use and caches them in the working
# directory unless told otherwise: once per machine, not once per checkout.
os.environ.setdefault("CYDR_CACHE_DIR", CYDR_CACHE_DIR)  # tests/warm_codecs.py fills it
import pyzeros
import zenoh
from ros2_pyterfaces.cyclone.builtin_interfaces.msg import Duration
from ros2_pyterfaces.cyclone.trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint
from ros2_pyterfaces.cyclone.unique_identifier_msgs.msg import UUID
from zenoh_ros2_sdk import ROS2Subscriber

from services.ros2_bridge import interfaces
from services.ros2_bridge.action import ACTION_NAME, GoalStatus
from services.ros2_bridge.service import Ros2Bridge
from tests import ros2_pyterfaces_types as fjt
from tests.ros2.test_ros2_bridge import (
    JOINTS,
    LATCHED,
    Collector,
    _cosine,
    bridge,  # noqa: F401 (fixture)
    sdk_session,
    use_shipped_definitions,
)
from tests.ros2.test_ros2_system import _bus_ready, wait_until

T = TypeVar("T")
PREFIX = f"{ACTION_NAME}/_action"


def run_pyzeros(session: zenoh.Session, scenario: Callable[[], Awaitable[T]]) -> T:
    """Run ``scenario`` with pyzeros's default node on ``session`` (a client of our router).

    The time-out is long because the first run on a machine compiles pyzeros's codecs.
    """
    with pyzeros.auto_context(node="pyzeros_client", zenoh_session=session):
        return asyncio.run(asyncio.wait_for(scenario(), timeout=600))


async def call(service_type: Any, name: str, request: Any) -> Any:
    client = pyzeros.Client(service_type, f"{PREFIX}/{name}")
    try:
        await client.wait_for_service()
        return await client.call_async(request)
    finally:
        client.close()


def goal_request(goal_id: bytes, rows: list[tuple[float, list[float]]]) -> Any:
    points = [
        JointTrajectoryPoint(
            positions=list(q),
            time_from_start=Duration(sec=int(t), nanosec=round((t % 1) * 1e9)),
        )
        for t, q in rows
    ]
    trajectory = JointTrajectory(joint_names=list(JOINTS), points=points)
    return fjt.SendGoal.Request(goal_id=UUID(uuid=goal_id), goal=fjt.Goal(trajectory=trajectory))


def test_the_action_types_hash_as_rosidl_and_as_an_independent_implementation() -> None:
    # ros2-pyterfaces computes its hashes from its own classes; rosbags from the shipped files
    for service_type, name in (
        (fjt.SendGoal, f"{fjt.FJT}_SendGoal"),
        (fjt.GetResult, f"{fjt.FJT}_GetResult"),
        (fjt.CancelGoal, interfaces.CANCEL_GOAL),
    ):
        assert service_type.hash_rihs01() == interfaces.type_hash(name), name
    # and the value of a Jazzy graph (rmw_zenoh key expression of /fibonacci's cancel_goal)
    assert interfaces.type_hash(interfaces.CANCEL_GOAL) == (
        "RIHS01_573d8b0a534451d7bc2ac8c5ffde8ac14b8593b7001175d0cd6516dcbeb8689a"
    )
    # a request serialized by ros2-pyterfaces decodes with the bridge's typestore
    request = goal_request(bytes(range(16)), [(0.0, [0.0, 0.1, 0.2]), (1.5, [0.3, 0.2, 0.1])])
    decoded = interfaces.deserialize(bytes(request.serialize()), f"{fjt.FJT}_SendGoal_Request")
    assert bytes(decoded.goal_id.uuid) == bytes(range(16))
    assert list(decoded.goal.trajectory.joint_names) == list(JOINTS)
    assert decoded.goal.trajectory.points[1].time_from_start.nanosec == 500_000_000
    assert list(decoded.goal.trajectory.points[1].positions) == [0.3, 0.2, 0.1]


def test_a_goal_before_any_model_is_rejected_and_its_result_says_why(
    bridge: tuple[zenoh.Session, Ros2Bridge],  # noqa: F811
    zenoh_session: Callable[[], zenoh.Session],
) -> None:
    session = zenoh_session()  # the client's own session, as a ROS 2 node has
    goal_id = uuid.uuid4().bytes

    async def scenario() -> tuple[Any, Any, Any, Any]:
        sent = await call(fjt.SendGoal, "send_goal", goal_request(goal_id, [(0.0, [0, 0, 0])]))
        result = await call(fjt.GetResult, "get_result", fjt.GetResult.Request(UUID(goal_id)))
        unknown = await call(
            fjt.GetResult, "get_result", fjt.GetResult.Request(UUID(uuid.uuid4().bytes))
        )
        info = fjt.GoalInfo(goal_id=UUID(uuid.uuid4().bytes))
        cancel = await call(fjt.CancelGoal, "cancel_goal", fjt.CancelGoal.Request(info))
        return sent, result, unknown, cancel

    sent, result, unknown, cancel = run_pyzeros(session, scenario)
    assert sent.accepted is False
    assert result.status == GoalStatus.UNKNOWN and result.result.error_code == -1
    assert "no model" in result.result.error_string
    assert unknown.result.error_string == "unknown goal id"
    assert cancel.return_code == 2 and cancel.goals_canceling == []  # ERROR_UNKNOWN_GOAL_ID


def _statuses(collected: Collector, goal_id: bytes) -> list[int]:
    """The goal's status in each GoalStatusArray received, repeats dropped."""
    out: list[int] = []
    with collected.lock:
        for array in collected.items:
            for status in array.status_list:
                if bytes(status.goal_info.goal_id.uuid) == goal_id and (
                    not out or out[-1] != status.status
                ):
                    out.append(int(status.status))
    return out


@pytest.mark.slow
def test_moirs_up_ros2_executes_rejects_and_cancels_follow_joint_trajectory_goals(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from moirs.harness import UpProcess

    only = ("sim", "discovery", "modelgen", "actuator-bus")
    with UpProcess(tmp_path, only=only, extra=["--ros2"]) as up:
        up.wait_info(lambda i: i.get("dof") == 3)
        wait_until(lambda: _bus_ready(up.session), 90, lambda: "the bus to be ready")
        use_shipped_definitions(monkeypatch)
        sdk = sdk_session(up.endpoint)
        feedback, status, states, description = Collector(), Collector(), Collector(), Collector()
        subs = [
            ROS2Subscriber("/robot_description", interfaces.STRING, description, qos=LATCHED),
            ROS2Subscriber(f"{PREFIX}/feedback", f"{fjt.FJT}_FeedbackMessage", feedback),
            ROS2Subscriber(f"{PREFIX}/status", interfaces.GOAL_STATUS_ARRAY, status, qos=LATCHED),
            ROS2Subscriber("/joint_states", interfaces.JOINT_STATE, states),
        ]
        try:
            # the bridge is up (its process may start well after the bus under load)
            description.wait(1, 120, "/robot_description from the bridge")
            start = np.array(states.wait(1, 60, "/joint_states")[-1].position)
            goal = start + np.array([0.3, -0.2, 0.25])
            too_fast, done, canceled = (uuid.uuid4().bytes for _ in range(3))

            async def execute() -> tuple[Any, ...]:
                rejected = await call(
                    fjt.SendGoal, "send_goal", goal_request(too_fast, _cosine(start, goal, 0.2))
                )
                why = await call(fjt.GetResult, "get_result", fjt.GetResult.Request(UUID(too_fast)))
                accepted = await call(
                    fjt.SendGoal, "send_goal", goal_request(done, _cosine(start, goal, 2.5))
                )
                # answered when the goal ends
                result = await call(fjt.GetResult, "get_result", fjt.GetResult.Request(UUID(done)))
                return rejected, why, accepted, result

            rejected, why, accepted, result = run_pyzeros(up.session, execute)
            assert rejected.accepted is False
            assert why.result.error_string.startswith("refused"), why.result.error_string
            assert accepted.accepted is True and accepted.stamp.sec > 1_700_000_000
            assert result.status == GoalStatus.SUCCEEDED, result.result.error_string
            assert result.result.error_code == 0
            with states.lock:
                assert np.all(abs(np.array(states.items[-1].position) - goal) < 0.01)
            mine = [m.feedback for m in feedback.items if bytes(m.goal_id.uuid) == done]
            assert len(mine) >= 10, f"{len(mine)} feedback messages in a 2.5 s goal"
            stamps = [m.header.stamp.sec + m.header.stamp.nanosec / 1e9 for m in mine]
            print(
                f"feedback: {len(mine)} messages, {(len(mine) - 1) / (stamps[-1] - stamps[0]):.1f} Hz"
            )
            for message in mine:
                assert list(message.joint_names) == list(JOINTS)
                np.testing.assert_allclose(
                    message.error.positions,
                    np.array(message.desired.positions) - message.actual.positions,
                )
            np.testing.assert_allclose(mine[-1].desired.positions, goal, atol=1e-3)
            wait_until(
                lambda: _statuses(status, done)[-1:] == [GoalStatus.SUCCEEDED],
                10,
                lambda: f"status SUCCEEDED; saw {_statuses(status, done)}",
            )
            seen = _statuses(status, done)
            assert seen == [GoalStatus.ACCEPTED, GoalStatus.EXECUTING, GoalStatus.SUCCEEDED]

            # A slow move back, canceled on its way: the bus stops smoothly, short of the start.
            async def cancel() -> tuple[Any, ...]:
                sent = await call(
                    fjt.SendGoal, "send_goal", goal_request(canceled, _cosine(goal, start, 8.0))
                )
                pending = asyncio.ensure_future(
                    call(fjt.GetResult, "get_result", fjt.GetResult.Request(UUID(canceled)))
                )
                while not any(bytes(m.goal_id.uuid) == canceled for m in feedback.items):
                    await asyncio.sleep(0.05)
                info = fjt.GoalInfo(goal_id=UUID(canceled))
                answer = await call(fjt.CancelGoal, "cancel_goal", fjt.CancelGoal.Request(info))
                return sent, answer, await pending

            sent, answer, result = run_pyzeros(up.session, cancel)
            assert sent.accepted is True
            assert answer.return_code == 0
            assert [bytes(g.goal_id.uuid) for g in answer.goals_canceling] == [canceled]
            assert result.status == GoalStatus.CANCELED, result.result.error_string
            assert "stopped" in result.result.error_string
            with states.lock:
                last = np.array(states.items[-1].position)
            assert np.all(abs(last - start) > 0.01), f"stopped at {last}, start {start}"
            wait_until(
                lambda: _statuses(status, canceled)[-1:] == [GoalStatus.CANCELED],
                10,
                lambda: f"status CANCELED; saw {_statuses(status, canceled)}",
            )
            assert GoalStatus.CANCELING in _statuses(status, canceled)
        finally:
            for sub in subs:
                sub.close()
            sdk.close()
