"""What the bus streams: the model it drives, the checks a trajectory must pass, and setpoints.

A *motion* gives the setpoint ``(q, v, a)`` of every joint at a time ``t_s`` since it began:

- :class:`Hold`: stand still at ``q``;
- :class:`TrajectoryMotion`: a planner trajectory, quintic Hermite between its points (uses
  ``q``, ``v`` and ``a`` of both ends, so position, velocity and acceleration are continuous);
- :class:`StopMotion`: from a setpoint to rest with ruckig (community edition, velocity
  interface with target velocity 0) under each joint's acceleration and jerk limits.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import ruckig
from numpy.typing import NDArray

from common.fabric.exceptions import MoirsError
from common.fabric.messages import ModelInfo, Trajectory
from common.model.catalogue import Catalogue, default_catalogue
from common.model.sequence import Sequence as UnitSequence
from common.model.sequence import format_sequence, parse_sequence

__all__ = [
    "DEFAULT_ACCELERATION_RAD_S2",
    "DEFAULT_JERK_RAD_S3",
    "DEFAULT_START_TOLERANCE_RAD",
    "BusModel",
    "Hold",
    "JointLimits",
    "Motion",
    "StopMotion",
    "TrajectoryMotion",
    "TrajectoryRefused",
    "bus_model",
    "check_trajectory",
]

#: stop limits when model/info gives none (docs/actuator-bus.md §Stop)
DEFAULT_ACCELERATION_RAD_S2 = 10.0
DEFAULT_JERK_RAD_S3 = 100.0
#: how far a trajectory's first point may be from the measured position
DEFAULT_START_TOLERANCE_RAD = 0.05
#: rounding slack on limit checks (a planner's samples sit exactly on the limits)
_LIMIT_SLACK = 1e-6

Array = NDArray[np.float64]


class TrajectoryRefused(MoirsError):
    """A trajectory the bus will not execute; the message is the reason on ``bus/status``."""


@dataclass(frozen=True, slots=True)
class JointLimits:
    lower_rad: float
    upper_rad: float
    velocity_rad_s: float
    effort_nm: float
    acceleration_rad_s2: float = DEFAULT_ACCELERATION_RAD_S2
    jerk_rad_s3: float = DEFAULT_JERK_RAD_S3


@dataclass(frozen=True, slots=True)
class BusModel:
    """The arm the bus drives: joint ``i`` is the module at position ``i + 1``, node ``i + 1``."""

    model_id: str
    sequence: str
    joint_names: tuple[str, ...]
    node_ids: tuple[int, ...]
    kinds: tuple[str, ...]
    limits: tuple[JointLimits, ...]

    @property
    def dof(self) -> int:
        return len(self.joint_names)

    def module_label(self, joint: int) -> str:
        """``module 3 (node 3, L)`` for joint index 2."""
        return f"module {joint + 1} (node {self.node_ids[joint]}, {self.kinds[joint]})"


def bus_model(
    model_id: str,
    sequence: str | UnitSequence,
    info: ModelInfo | None = None,
    catalogue: Catalogue | None = None,
) -> BusModel:
    """The bus model of a sequence; limits from ``info`` where it has them, else the catalogue."""
    seq = parse_sequence(sequence) if isinstance(sequence, str) else sequence
    cat = catalogue or default_catalogue()
    n = len(seq.units)
    names = (
        tuple(info.joint_names) if info is not None else tuple(f"joint_{i + 1}" for i in range(n))
    )
    if len(names) != n:
        raise MoirsError(f"model {model_id}: {len(names)} joint names for {n} modules")
    limits = []
    for i, unit in enumerate(seq.units):
        act = cat.actuators[unit.kind]
        given = dict(info.limits[i]) if info is not None and info.limits else {}
        limits.append(
            JointLimits(
                lower_rad=float(given.get("lower", -act.position_limit_rad)),
                upper_rad=float(given.get("upper", act.position_limit_rad)),
                velocity_rad_s=float(given.get("velocity", act.velocity_limit_rad_s)),
                effort_nm=float(given.get("effort", act.peak_torque_nm)),
                acceleration_rad_s2=float(given.get("acceleration", DEFAULT_ACCELERATION_RAD_S2)),
                jerk_rad_s3=float(given.get("jerk", DEFAULT_JERK_RAD_S3)),
            )
        )
    return BusModel(
        model_id,
        format_sequence(seq),
        names,
        tuple(range(1, n + 1)),
        tuple(u.kind for u in seq.units),
        tuple(limits),
    )


def check_trajectory(
    model: BusModel,
    trajectory: Trajectory,
    q_measured: Sequence[float] | Array,
    start_tolerance_rad: float = DEFAULT_START_TOLERANCE_RAD,
) -> None:
    """Raise :class:`TrajectoryRefused` naming the first reason not to execute ``trajectory``."""
    if trajectory.model_id != model.model_id:
        raise TrajectoryRefused(
            f"trajectory is for model {trajectory.model_id}, the current model is "
            f"{model.model_id} ({model.sequence}): re-plan"
        )
    if tuple(trajectory.joint_names) != model.joint_names:
        raise TrajectoryRefused(
            f"trajectory joints {list(trajectory.joint_names)} are not the model's "
            f"{list(model.joint_names)}"
        )
    for k, point in enumerate(trajectory.points):
        for j, lim in enumerate(model.limits):
            q, v = point.q[j], point.v[j]
            if not (math.isfinite(q) and math.isfinite(v) and math.isfinite(point.a[j])):
                raise TrajectoryRefused(
                    f"point {k} ({point.t} s): {model.joint_names[j]} is "
                    f"not finite (q={q}, v={v}, a={point.a[j]})"
                )
            if not lim.lower_rad - _LIMIT_SLACK <= q <= lim.upper_rad + _LIMIT_SLACK:
                raise TrajectoryRefused(
                    f"point {k} ({point.t} s): {model.joint_names[j]} q={q:.4f} rad is outside "
                    f"its limits [{lim.lower_rad:.4f}, {lim.upper_rad:.4f}] rad"
                )
            if abs(v) > lim.velocity_rad_s + _LIMIT_SLACK:
                raise TrajectoryRefused(
                    f"point {k} ({point.t} s): {model.joint_names[j]} v={v:.4f} rad/s is over "
                    f"its velocity limit {lim.velocity_rad_s:.4f} rad/s"
                )
    start = np.asarray(trajectory.points[0].q) - np.asarray(q_measured)
    worst = int(np.argmax(np.abs(start)))
    if abs(start[worst]) > start_tolerance_rad:
        raise TrajectoryRefused(
            f"trajectory starts {abs(start[worst]):.4f} rad from the measured position of "
            f"{model.joint_names[worst]} (tolerance {start_tolerance_rad} rad): re-plan from "
            f"the current joint states"
        )


class Motion:
    """Setpoints over time; ``sample(t_s)`` returns ``(q, v, a)`` arrays, one value per joint."""

    duration_s: float = 0.0

    def sample(self, t_s: float) -> tuple[Array, Array, Array]:
        raise NotImplementedError

    def done(self, t_s: float) -> bool:
        return t_s >= self.duration_s


class Hold(Motion):
    def __init__(self, q: Sequence[float] | Array) -> None:
        self.q = np.array(q, dtype=float)
        self._zero = np.zeros_like(self.q)

    def sample(self, t_s: float) -> tuple[Array, Array, Array]:
        return self.q, self._zero, self._zero


class TrajectoryMotion(Motion):
    """Quintic Hermite through the points of a trajectory (times relative to its first)."""

    def __init__(self, trajectory: Trajectory) -> None:
        pts = trajectory.points
        t0 = pts[0].t
        self.t = np.array([p.t - t0 for p in pts])
        self.q = np.array([p.q for p in pts], dtype=float)
        self.v = np.array([p.v for p in pts], dtype=float)
        self.a = np.array([p.a for p in pts], dtype=float)
        self.duration_s = float(self.t[-1])
        self._k = 0

    def sample(self, t_s: float) -> tuple[Array, Array, Array]:
        if t_s >= self.duration_s or len(self.t) == 1:
            return self.q[-1], np.zeros(self.q.shape[1]), np.zeros(self.q.shape[1])
        t_s = max(t_s, 0.0)
        k = self._k if self.t[self._k] <= t_s else 0  # time only moves forward while streaming
        while self.t[k + 1] < t_s or self.t[k + 1] == self.t[k]:
            k += 1
        self._k = k
        h = self.t[k + 1] - self.t[k]
        s = (t_s - self.t[k]) / h
        q0, q1 = self.q[k], self.q[k + 1]
        v0, v1 = self.v[k] * h, self.v[k + 1] * h
        a0, a1 = self.a[k] * h * h, self.a[k + 1] * h * h
        # quintic Hermite in monomial form: p(s) = c0 + c1 s + ... + c5 s^5, s in [0, 1]
        c3 = 10 * (q1 - q0) - 6 * v0 - 4 * v1 - 1.5 * a0 + 0.5 * a1
        c4 = -15 * (q1 - q0) + 8 * v0 + 7 * v1 + 1.5 * a0 - a1
        c5 = 6 * (q1 - q0) - 3 * v0 - 3 * v1 - 0.5 * a0 + 0.5 * a1
        c2 = 0.5 * a0
        q = q0 + s * (v0 + s * (c2 + s * (c3 + s * (c4 + s * c5))))
        v = (v0 + s * (2 * c2 + s * (3 * c3 + s * (4 * c4 + s * 5 * c5)))) / h
        a = (2 * c2 + s * (6 * c3 + s * (12 * c4 + s * 20 * c5))) / (h * h)
        return q, v, a


class StopMotion(Motion):
    """Rest from ``(q, v, a)`` under ``limits``: ruckig's time-optimal, time-synchronised stop."""

    def __init__(self, q: Array, v: Array, a: Array, limits: Sequence[JointLimits]) -> None:
        n = len(q)
        inp = ruckig.InputParameter(n)
        inp.control_interface = ruckig.ControlInterface.Velocity
        inp.current_position = [float(x) for x in q]
        inp.current_velocity = [float(x) for x in v]
        # Start inside the acceleration limits, or ruckig has no valid profile.
        inp.current_acceleration = [
            float(np.clip(x, -lim.acceleration_rad_s2, lim.acceleration_rad_s2))
            for x, lim in zip(a, limits, strict=True)
        ]
        inp.target_velocity = [0.0] * n
        inp.target_acceleration = [0.0] * n
        inp.max_velocity = [
            max(lim.velocity_rad_s, abs(float(x))) for lim, x in zip(limits, v, strict=True)
        ]
        inp.max_acceleration = [lim.acceleration_rad_s2 for lim in limits]
        inp.max_jerk = [lim.jerk_rad_s3 for lim in limits]
        self.trajectory = ruckig.Trajectory(n)
        result = ruckig.Ruckig(n).calculate(inp, self.trajectory)
        if result not in (ruckig.Result.Working, ruckig.Result.Finished):
            raise MoirsError(f"ruckig found no stop from v={list(v)}: {result}")
        self.duration_s = float(self.trajectory.duration)
        self.limits = tuple(limits)

    def sample(self, t_s: float) -> tuple[Array, Array, Array]:
        q, v, a = self.trajectory.at_time(min(max(t_s, 0.0), self.duration_s))
        return np.asarray(q), np.asarray(v), np.asarray(a)
