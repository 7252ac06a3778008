"""``control_msgs/action/FollowJointTrajectory`` on rmw_zenoh, executed by the actuator bus.

What MoveIt 2's ``moveit_simple_controller_manager`` drives an arm with. On rmw_zenoh an
action ``/NAME`` is three services and two topics (rcl_action's names):

| entity | name | type |
|---|---|---|
| service | ``/NAME/_action/send_goal`` | ``control_msgs/action/FollowJointTrajectory_SendGoal`` |
| service | ``/NAME/_action/get_result`` | ``control_msgs/action/FollowJointTrajectory_GetResult`` |
| service | ``/NAME/_action/cancel_goal`` | ``action_msgs/srv/CancelGoal`` |
| topic | ``/NAME/_action/feedback`` | ``control_msgs/action/FollowJointTrajectory_Feedback...`` |
| topic | ``/NAME/_action/status`` | ``action_msgs/msg/GoalStatusArray`` (transient local) |

A goal's trajectory goes to ``bus/trajectory`` like every other (converted by
:func:`convert.trajectory`), so the bus applies its checks; the send_goal reply waits for the
bus's answer: a refusal is a rejected goal, its reason in the result's ``error_string``. The
goal's status then follows ``bus/status``: executing; succeeded when the bus is idle with the
trajectory done; aborted on a fault or a stop that was not this cancel; canceled after a
cancel, which is a ``bus/stop`` (the bus's smooth stop).
"""

from __future__ import annotations

import queue
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from common.fabric import keys
from common.fabric.exceptions import MoirsError
from common.fabric.messages import JointState, ModelInfo, Status, Stop, Trajectory
from common.fabric.service import NoAnswerError, Service, command, put
from services.actuator_bus.client import execute_on_bus
from services.ros2_bridge import convert, interfaces
from services.ros2_bridge.rmw import LATCHED, RosNode, RosResponder

__all__ = ["ACTION_NAME", "FEEDBACK_PERIOD_S", "FollowJointTrajectoryServer", "GoalStatus"]

#: MoveIt's controller ``moirs`` with ``action_ns: follow_joint_trajectory`` (moirs export --moveit)
ACTION_NAME = "/moirs/follow_joint_trajectory"
#: feedback at most this often while a goal runs (the bus's joint states come at 100 Hz)
FEEDBACK_PERIOD_S = 0.02
#: goals kept for get_result and the status array after they end
KEPT_GOALS = 32
FJT = interfaces.FOLLOW_JOINT_TRAJECTORY


class GoalStatus:
    """``action_msgs/msg/GoalStatus`` codes."""

    UNKNOWN, ACCEPTED, EXECUTING, CANCELING, SUCCEEDED, CANCELED, ABORTED = range(7)
    TERMINAL = frozenset({SUCCEEDED, CANCELED, ABORTED})


#: control_msgs FollowJointTrajectory result codes
SUCCESSFUL, INVALID_GOAL, INVALID_JOINTS, PATH_TOLERANCE_VIOLATED = 0, -1, -2, -4
# cancel_goal return codes
ERROR_NONE, ERROR_REJECTED, ERROR_UNKNOWN_GOAL_ID, ERROR_GOAL_TERMINATED = 0, 1, 2, 3


@dataclass
class _Goal:
    goal_id: bytes
    stamp_ns: int
    trajectory: Trajectory | None  # None: rejected
    status: int = GoalStatus.ACCEPTED
    error_code: int = SUCCESSFUL
    error_string: str = ""
    started_s: float = 0.0  # monotonic, when the bus accepted it
    running: bool = False  # the bus said executing since it accepted it
    announced: bool = False  # its ACCEPTED is on the status topic
    waiting: list[RosResponder] = field(default_factory=list)


def _types() -> Any:
    return interfaces.typestore().types


def sample(trajectory: Trajectory, t_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Positions and velocities of ``trajectory`` at ``t_s``: cubic Hermite between points."""
    points = trajectory.points
    times = np.array([p.t for p in points])
    if t_s <= times[0] or len(points) == 1:
        return np.array(points[0].q), np.array(points[0].v)
    if t_s >= times[-1]:
        return np.array(points[-1].q), np.array(points[-1].v)
    i = int(np.searchsorted(times, t_s)) - 1
    h = times[i + 1] - times[i]
    s = (t_s - times[i]) / h
    q0, q1 = np.array(points[i].q), np.array(points[i + 1].q)
    v0, v1 = np.array(points[i].v) * h, np.array(points[i + 1].v) * h
    q = (
        (2 * s**3 - 3 * s**2 + 1) * q0
        + (s**3 - 2 * s**2 + s) * v0
        + (-2 * s**3 + 3 * s**2) * q1
        + (s**3 - s**2) * v1
    )
    dq = (
        (6 * s**2 - 6 * s) * q0
        + (3 * s**2 - 4 * s + 1) * v0
        + (-6 * s**2 + 6 * s) * q1
        + (3 * s**2 - 2 * s) * v1
    ) / h
    return q, dq


class FollowJointTrajectoryServer:
    """The action on ``node``; the bridge feeds it the bus's status and joint states."""

    def __init__(
        self,
        service: Service,
        node: RosNode,
        model: Callable[[], ModelInfo | None],
        name: str = ACTION_NAME,
    ) -> None:
        self.service = service
        self.name = name
        self._model = model
        self._lock = threading.Lock()
        self._goals: OrderedDict[bytes, _Goal] = OrderedDict()
        self._rejected: OrderedDict[bytes, _Goal] = OrderedDict()
        self._active: _Goal | None = None
        self._last_feedback_s = 0.0
        prefix = f"{name}/_action"
        self.feedback = node.publisher(f"{prefix}/feedback", f"{FJT}_FeedbackMessage")
        self.status = node.publisher(f"{prefix}/status", interfaces.GOAL_STATUS_ARRAY, LATCHED)
        # Goals and cancels wait for the bus's answer: on one thread of their own, in order,
        # never on a Zenoh callback.
        self._work: queue.Queue[Callable[[], None] | None] = queue.Queue()
        # declared once, so that it knows whether the bus serves the query form of the command
        self._bus_querier = service.track(
            service.session.declare_querier(keys.bus_trajectory(service.robot))
        )
        self._worker = threading.Thread(target=self._run, daemon=True, name="ros2-action")
        self._worker.start()
        node.service(f"{prefix}/send_goal", f"{FJT}_SendGoal", self._on_send_goal)
        node.service(f"{prefix}/get_result", f"{FJT}_GetResult", self._on_get_result)
        node.service(f"{prefix}/cancel_goal", interfaces.CANCEL_GOAL, self._on_cancel)
        self._publish_status()

    def close(self) -> None:
        self._work.put(None)
        self._worker.join(timeout=5)

    def _run(self) -> None:
        while (job := self._work.get()) is not None:
            self.service.guard("ROS 2 action", lambda _: job())(None)

    # -- services ---------------------------------------------------------------------------
    def _on_send_goal(self, request: Any, responder: RosResponder) -> None:
        self._work.put(lambda: self._send_goal(request, responder))

    def _send_goal(self, request: Any, responder: RosResponder) -> None:
        goal_id = bytes(request.goal_id.uuid)
        goal, reason = self._to_bus(goal_id, request.goal)
        if goal is None:
            goal = _Goal(goal_id, time.time_ns(), None, GoalStatus.UNKNOWN, *reason)
            with self._lock:
                self._keep(self._rejected, goal)
            self.service.log.warning("FollowJointTrajectory goal rejected: %s", reason[1])
        accepted = goal.trajectory is not None
        responder.send(
            _types()[f"{FJT}_SendGoal_Response"](
                accepted=accepted, stamp=convert.stamp(goal.stamp_ns)
            )
        )
        if not accepted:
            return
        self._publish_status()  # ACCEPTED, before EXECUTING
        with self._lock:
            goal.announced = True
            # executing already, when the bus said so before it answered
            running = goal.running and goal.status == GoalStatus.ACCEPTED
            if running:
                goal.status = GoalStatus.EXECUTING
        if running:
            self._publish_status()

    def _to_bus(self, goal_id: bytes, ros_goal: Any) -> tuple[_Goal | None, tuple[int, str]]:
        """Send the goal's trajectory to the bus: the goal once accepted, or why not."""
        info = self._model()
        if info is None:
            return None, (INVALID_GOAL, "refused: no model yet (no model/info from modelgen)")
        if len(ros_goal.multi_dof_trajectory.joint_names):
            return None, (INVALID_JOINTS, "refused: the arm has no multi-DOF joints")
        try:
            trajectory = convert.trajectory(ros_goal.trajectory, info.model_id, info.joint_names)
        except MoirsError as exc:
            return None, (INVALID_GOAL, f"refused: {exc}")
        code = (
            INVALID_GOAL
            if sorted(trajectory.joint_names) == sorted(info.joint_names)
            else INVALID_JOINTS
        )
        with self._lock:
            if self._active is not None:
                return None, (INVALID_GOAL, "refused: busy with another goal; cancel it first")
            # active before the bus answers: its "executing" may come before the answer does
            goal = self._active = _Goal(goal_id, time.time_ns(), trajectory)
        accepted, reason = self._execute(trajectory)
        with self._lock:
            if not accepted:
                self._active = None
                return None, (code, reason)
            goal.started_s = time.monotonic()
            self._keep(self._goals, goal)
        self.service.log.info("FollowJointTrajectory goal accepted: %s", reason)
        return goal, (SUCCESSFUL, "")

    def _execute(self, trajectory: Trajectory) -> tuple[bool, str]:
        session, robot = self.service.session, self.service.robot
        key = keys.bus_trajectory(robot)
        if self._bus_querier.matching_status.matching:
            # the bus answers the query form with an Ack
            try:
                ack = command(session, key, trajectory, timeout_s=10.0)
            except NoAnswerError as exc:
                return False, f"refused: {exc}"
            return ack.accepted, ack.reason or ack.result
        answer = execute_on_bus(session, robot, trajectory)  # put, then bus/status
        return answer.accepted, answer.reason

    def _on_get_result(self, request: Any, responder: RosResponder) -> None:
        goal_id = bytes(request.goal_id.uuid)
        with self._lock:
            goal = self._goals.get(goal_id) or self._rejected.get(goal_id)
            if goal is not None and goal.status not in GoalStatus.TERMINAL | {GoalStatus.UNKNOWN}:
                goal.waiting.append(responder)  # answered when the goal ends
                return
        responder.send(_result(goal))

    def _on_cancel(self, request: Any, responder: RosResponder) -> None:
        self._work.put(lambda: self._cancel(request, responder))

    def _cancel(self, request: Any, responder: RosResponder) -> None:
        goal_id = bytes(request.goal_info.goal_id.uuid)
        stamp = request.goal_info.stamp
        before_ns = int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)
        any_id = not any(goal_id)
        with self._lock:
            if not any_id and goal_id not in self._goals:
                code, canceling = ERROR_UNKNOWN_GOAL_ID, []
            else:
                matching = [
                    g
                    for g in self._goals.values()
                    if (any_id and before_ns == 0)
                    or g.goal_id == goal_id
                    or (before_ns and g.stamp_ns <= before_ns)
                ]
                canceling = [g for g in matching if g.status not in GoalStatus.TERMINAL]
                for goal in canceling:
                    goal.status = GoalStatus.CANCELING
                if canceling:
                    code = ERROR_NONE
                elif matching and not any_id:
                    code = ERROR_GOAL_TERMINATED
                else:
                    code = ERROR_REJECTED
        if canceling:
            self._publish_status()  # CANCELING, before the stop can end the goal
            reason = f"ROS 2 cancel of {self.name}"
            put(self.service.session, keys.bus_stop(self.service.robot), Stop(reason))
        types = _types()
        responder.send(
            types[f"{interfaces.CANCEL_GOAL}_Response"](
                return_code=code, goals_canceling=[_goal_info(g) for g in canceling]
            )
        )

    # -- from the bus -----------------------------------------------------------------------
    def on_bus_status(self, status: Status) -> None:
        """Move the running goal along with the bus's state."""
        with self._lock:
            goal = self._active
            if goal is None:
                return
            if status.state in ("executing", "stopping"):
                goal.running = True
                changed = goal.announced and goal.status == GoalStatus.ACCEPTED
                if changed:
                    goal.status = GoalStatus.EXECUTING
            elif status.state == "fault" and goal.running:
                changed = self._end(
                    goal, GoalStatus.ABORTED, PATH_TOLERANCE_VIOLATED, status.reason
                )
            elif status.state == "idle" and goal.running:
                if goal.status == GoalStatus.CANCELING:
                    changed = self._end(goal, GoalStatus.CANCELED, SUCCESSFUL, status.reason)
                elif status.reason == "trajectory done":
                    changed = self._end(goal, GoalStatus.SUCCEEDED, SUCCESSFUL, "")
                else:
                    changed = self._end(goal, GoalStatus.ABORTED, INVALID_GOAL, status.reason)
            else:
                changed = False
        if changed:
            self._publish_status()

    def _end(self, goal: _Goal, status: int, code: int, why: str) -> bool:
        goal.status, goal.error_code, goal.error_string = status, code, why
        self._active = None
        result = _result(goal)
        for responder in goal.waiting:
            responder.send(result)
        goal.waiting.clear()
        return True

    def on_joint_state(self, message: JointState) -> None:
        """Feedback for the running goal: desired, actual and their difference."""
        now = time.monotonic()
        with self._lock:
            goal = self._active
            if (
                goal is None
                or not goal.started_s
                or now - self._last_feedback_s < FEEDBACK_PERIOD_S
            ):
                return
            self._last_feedback_s = now
        trajectory = goal.trajectory
        assert trajectory is not None  # only accepted goals run
        where = {name: i for i, name in enumerate(message.name)}
        index = [where[name] for name in trajectory.joint_names]
        q = np.array(message.position)[index]
        v = np.array(message.velocity)[index] if message.velocity else np.zeros(len(index))
        t_s = now - goal.started_s
        q_d, v_d = sample(trajectory, t_s)
        types = _types()
        point = types["trajectory_msgs/msg/JointTrajectoryPoint"]
        empty = np.zeros(0)
        from_start = _types()["builtin_interfaces/msg/Duration"](
            sec=int(t_s), nanosec=int((t_s % 1) * 1e9)
        )

        def at(positions: np.ndarray, velocities: np.ndarray) -> Any:
            return point(
                positions=positions,
                velocities=velocities,
                accelerations=empty,
                effort=empty,
                time_from_start=from_start,
            )

        multi = types["trajectory_msgs/msg/MultiDOFJointTrajectoryPoint"](
            transforms=[], velocities=[], accelerations=[], time_from_start=from_start
        )
        feedback = types[f"{FJT}_Feedback"](
            header=types["std_msgs/msg/Header"](stamp=convert.stamp(message.stamp_ns), frame_id=""),
            joint_names=list(trajectory.joint_names),
            desired=at(q_d, v_d),
            actual=at(q, v),
            error=at(q_d - q, v_d - v),
            multi_dof_joint_names=[],
            multi_dof_desired=multi,
            multi_dof_actual=multi,
            multi_dof_error=multi,
        )
        self.feedback.publish(
            types[f"{FJT}_FeedbackMessage"](goal_id=_uuid(goal.goal_id), feedback=feedback)
        )

    # -- helpers ----------------------------------------------------------------------------
    @staticmethod
    def _keep(goals: OrderedDict[bytes, _Goal], goal: _Goal) -> None:
        goals[goal.goal_id] = goal
        while len(goals) > KEPT_GOALS:
            goals.popitem(last=False)

    def _publish_status(self) -> None:
        types = _types()
        with self._lock:
            statuses = [
                types["action_msgs/msg/GoalStatus"](goal_info=_goal_info(g), status=g.status)
                for g in self._goals.values()
            ]
        self.status.publish(types[interfaces.GOAL_STATUS_ARRAY](status_list=statuses))


def _uuid(goal_id: bytes) -> Any:
    return _types()["unique_identifier_msgs/msg/UUID"](uuid=np.frombuffer(goal_id, np.uint8))


def _goal_info(goal: _Goal) -> Any:
    return _types()["action_msgs/msg/GoalInfo"](
        goal_id=_uuid(goal.goal_id), stamp=convert.stamp(goal.stamp_ns)
    )


def _result(goal: _Goal | None) -> Any:
    types = _types()
    result = types[f"{FJT}_Result"](
        error_code=goal.error_code if goal else INVALID_GOAL,
        error_string=goal.error_string if goal else "unknown goal id",
    )
    status = goal.status if goal else GoalStatus.UNKNOWN
    return types[f"{FJT}_GetResult_Response"](status=status, result=result)
