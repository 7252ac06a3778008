"""moirs messages <-> ROS 2 messages (rosbags typestore objects); pure functions, no Zenoh.

- :func:`joint_state`: ``moirs.JointState`` -> ``sensor_msgs/msg/JointState`` (stamp from
  ``stamp_ns``, frame ``""``, the bus's joint names and units: rad, rad/s, N·m);
- :func:`tf_message`: frames.Transform list -> ``tf2_msgs/msg/TFMessage``;
- :func:`string`: text -> ``std_msgs/msg/String`` (the URDF, the status JSON);
- :func:`trajectory`: ``trajectory_msgs/msg/JointTrajectory`` -> ``moirs.Trajectory``, in the
  model's joint order, for ``bus/trajectory`` where the bus checks it like any other;
  :func:`joint_trajectory` the other way (``moirs export``).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from common.fabric.exceptions import MessageError
from common.fabric.messages import JointState, Trajectory, TrajectoryPoint
from common.fabric.validation import decode_json
from services.ros2_bridge import interfaces
from services.ros2_bridge.frames import Transform

__all__ = [
    "decode_joint_state",
    "duration_s",
    "joint_state",
    "joint_trajectory",
    "stamp",
    "string",
    "tf_message",
    "trajectory",
]

_NS = 1_000_000_000


def _types() -> Any:
    return interfaces.typestore().types


def stamp(stamp_ns: int) -> Any:
    """``builtin_interfaces/msg/Time`` of an integer ns since the UNIX epoch."""
    sec, nanosec = divmod(int(stamp_ns), _NS)
    return _types()["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec)


def _header(stamp_ns: int, frame_id: str = "") -> Any:
    return _types()["std_msgs/msg/Header"](stamp=stamp(stamp_ns), frame_id=frame_id)


def decode_joint_state(data: bytes) -> JointState:
    """A ``moirs.JointState`` from its JSON, on the hot path (the bridge, the export).

    JSON Schema validation costs more than the rest of the bridge's work for a joint state,
    so the fields are read directly; a missing field, a wrong type or mismatched lengths still
    raise :class:`MessageError` naming it.
    """
    JointState.check_size(len(data))
    try:
        obj = decode_json(data, "moirs.JointState")  # non-finite numbers refused here
        stamp_ns = obj["stamp_ns"]
        if isinstance(stamp_ns, bool) or not isinstance(stamp_ns, int):
            raise TypeError(f"stamp_ns must be an integer (ns), got {stamp_ns!r}")
        message = JointState(
            stamp_ns=stamp_ns,
            name=tuple(str(n) for n in obj["name"]),
            position=tuple(float(x) for x in obj["position"]),
            velocity=tuple(float(x) for x in obj.get("velocity", ())),
            effort=tuple(float(x) for x in obj.get("effort", ())),
        )
    except (ValueError, TypeError, KeyError, AttributeError) as exc:
        kind = "missing field" if isinstance(exc, KeyError) else type(exc).__name__
        raise MessageError(f"moirs.JointState: {kind}: {exc}") from None
    message.check()
    return message


def joint_state(message: JointState) -> Any:
    return _types()[interfaces.JOINT_STATE](
        header=_header(message.stamp_ns),
        name=list(message.name),
        position=np.asarray(message.position, dtype=np.float64),
        velocity=np.asarray(message.velocity, dtype=np.float64),
        effort=np.asarray(message.effort, dtype=np.float64),
    )


def string(text: str) -> Any:
    return _types()[interfaces.STRING](data=text)


def tf_message(transforms: Sequence[Transform], stamp_ns: int) -> Any:
    types = _types()
    vector3 = types["geometry_msgs/msg/Vector3"]
    quaternion = types["geometry_msgs/msg/Quaternion"]
    return types[interfaces.TF_MESSAGE](
        transforms=[
            types["geometry_msgs/msg/TransformStamped"](
                header=_header(stamp_ns, t.parent),
                child_frame_id=t.child,
                transform=types["geometry_msgs/msg/Transform"](
                    translation=vector3(*t.translation), rotation=quaternion(*t.rotation)
                ),
            )
            for t in transforms
        ]
    )


def duration_s(duration: Any) -> float:
    return float(duration.sec) + float(duration.nanosec) / _NS


def _derivative(values: np.ndarray, t: np.ndarray) -> np.ndarray:
    """d values / dt by central differences, zero at both ends (the arm starts and stops)."""
    out = np.zeros_like(values)
    if len(t) > 2:
        out[1:-1] = (values[2:] - values[:-2]) / (t[2:] - t[:-2])[:, None]
    return out


def _column(points: Sequence[Any], field: str, n: int, label: str) -> np.ndarray | None:
    """(m, n) array of one per-point field, or None when every point leaves it empty."""
    lengths = {len(getattr(p, field)) for p in points}
    if lengths == {0}:
        return None
    if lengths != {n}:
        raise MessageError(
            f"JointTrajectory: {label} must be empty or have {n} values (one per joint name) "
            f"at every point, got lengths {sorted(lengths)}"
        )
    return np.array([getattr(p, field) for p in points], dtype=float)


def trajectory(ros: Any, model_id: str, model_joints: Sequence[str]) -> Trajectory:
    """A ROS ``JointTrajectory`` as a moirs ``Trajectory`` for model ``model_id``.

    Points are reordered to ``model_joints`` when the names are a permutation of them;
    otherwise the names are kept, and the bus refuses them as it would on ``bus/trajectory``.
    Missing velocities (accelerations) are central differences of the positions (velocities)
    over ``time_from_start``, zero at the first and last point. ``header.stamp`` is not used:
    the bus starts a trajectory when it gets it.
    """
    names = [str(n) for n in ros.joint_names]
    n = len(names)
    points = list(ros.points)
    if not points:
        raise MessageError("JointTrajectory: no points")
    t = np.array([duration_s(p.time_from_start) for p in points])
    q = _column(points, "positions", n, "positions")
    if q is None:
        raise MessageError("JointTrajectory: every point needs positions")
    v = _column(points, "velocities", n, "velocities")
    v = _derivative(q, t) if v is None else v
    a = _column(points, "accelerations", n, "accelerations")
    a = _derivative(v, t) if a is None else a
    if sorted(names) == sorted(model_joints) and names != list(model_joints):
        order = [names.index(name) for name in model_joints]
        names, q, v, a = list(model_joints), q[:, order], v[:, order], a[:, order]
    message = Trajectory(
        model_id=model_id,
        joint_names=tuple(names),
        points=tuple(
            TrajectoryPoint(
                t=float(t[i]),
                q=tuple(float(x) for x in q[i]),
                v=tuple(float(x) for x in v[i]),
                a=tuple(float(x) for x in a[i]),
            )
            for i in range(len(points))
        ),
        stats={"source": "ros2:/moirs/joint_trajectory"},
    )
    message.check()
    return message


def joint_trajectory(message: Trajectory, stamp_ns: int = 0) -> Any:
    """A moirs ``Trajectory`` as ``trajectory_msgs/msg/JointTrajectory`` (effort empty)."""
    types = _types()
    point = types["trajectory_msgs/msg/JointTrajectoryPoint"]
    duration = types["builtin_interfaces/msg/Duration"]
    empty = np.zeros(0, dtype=np.float64)

    def from_start(t_s: float) -> Any:
        sec, nanosec = divmod(round(t_s * _NS), _NS)
        return duration(sec=int(sec), nanosec=int(nanosec))

    return types[interfaces.JOINT_TRAJECTORY](
        header=_header(stamp_ns),
        joint_names=list(message.joint_names),
        points=[
            point(
                positions=np.asarray(p.q, dtype=np.float64),
                velocities=np.asarray(p.v, dtype=np.float64),
                accelerations=np.asarray(p.a, dtype=np.float64),
                effort=empty,
                time_from_start=from_start(p.t),
            )
            for p in message.points
        ],
    )
