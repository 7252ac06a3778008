"""One plan request end to end, without Zenoh: goal -> IK -> path -> timing -> Trajectory.

:func:`plan_motion` is what the service's queryable runs, and what tests and the benchmark
call directly. Every failure is a :class:`PlanningError` whose ``kind`` is the error reply's.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from common.fabric.exceptions import PlanningError
from common.fabric.messages import PlanRequest, Trajectory, TrajectoryPoint
from services.planner.collision import CollisionChecker, CollisionOptions
from services.planner.escape import leave_padding
from services.planner.ik import PoseGoal, solve_goal
from services.planner.model import PlanningModel
from services.planner.planning import PLANNERS, plan_path
from services.planner.timing import time_path

__all__ = [
    "Goal",
    "PlanOptions",
    "PlannedMotion",
    "goal_from_request",
    "options_from_request",
    "plan_motion",
    "plan_motion_arrays",
]

_Array = NDArray[np.float64]
Goal = _Array | PoseGoal


@dataclass(frozen=True)
class PlanOptions:
    """Everything a request may tune; see ``docs/planner.md`` for the JSON names."""

    planner: str = "RRTConnect"
    timeout_s: float = 5.0
    seed: int = 0
    payload_kg: float = 0.0
    dt_s: float = 0.01
    torque_limit_ratio: float = 1.0
    collision: CollisionOptions = field(default_factory=CollisionOptions)
    #: how long the service lets a request wait for a model that is loading, s
    model_wait_s: float = 3.0
    #: try the checker's roadmap before OMPL (not a request option: tests and benchmarks
    #: turn it off to exercise or measure OMPL alone)
    roadmap: bool = True


def _number(
    options: Mapping[str, Any], name: str, default: float, low: float, high: float
) -> float:
    value = options.get(name, default)
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise PlanningError("bad_request", f"options.{name} must be a number, got {value!r}")
    if not low <= value <= high:
        raise PlanningError(
            "bad_request", f"options.{name}={value!r} is out of range [{low}, {high}]"
        )
    return float(value)


_KNOWN = {
    "planner",
    "timeout",
    "seed",
    "padding",
    "self_padding",
    "resolution",
    "dt",
    "torque_limit_ratio",
    "model_wait",
}


def options_from_request(request: PlanRequest) -> PlanOptions:
    """Validate ``request.options`` (and ``payload``); unknown option names are refused."""
    raw: Mapping[str, Any] = request.options or {}
    unknown = sorted(set(raw) - _KNOWN)
    if unknown:
        raise PlanningError(
            "bad_request", f"unknown options {unknown}; known: {', '.join(sorted(_KNOWN))}"
        )
    planner = raw.get("planner", "RRTConnect")
    if planner not in PLANNERS:
        raise PlanningError(
            "bad_request", f"options.planner {planner!r} is not one of {', '.join(PLANNERS)}"
        )
    seed = raw.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed < 2**31 - 1:
        raise PlanningError(
            "bad_request", f"options.seed must be an integer in [0, 2^31 - 2], got {seed!r}"
        )
    defaults = CollisionOptions()
    collision = CollisionOptions(
        padding_m=_number(raw, "padding", defaults.padding_m, 0.0, 0.5),
        self_padding_m=_number(raw, "self_padding", defaults.self_padding_m, 0.0, 0.1),
        resolution_m=_number(raw, "resolution", defaults.resolution_m, 1e-3, 0.1),
    )
    return PlanOptions(
        planner=planner,
        timeout_s=_number(raw, "timeout", 5.0, 1e-3, 60.0),
        seed=seed,
        payload_kg=float(request.payload or 0.0),
        dt_s=_number(raw, "dt", 0.01, 1e-3, 0.5),
        torque_limit_ratio=_number(raw, "torque_limit_ratio", 1.0, 0.05, 1.0),
        collision=collision,
        model_wait_s=_number(raw, "model_wait", PlanOptions.model_wait_s, 0.0, 60.0),
    )


def _joints(values: Any, pm: PlanningModel, what: str) -> _Array:
    q = np.asarray(values, dtype=float)
    if q.shape != (pm.nq,):
        raise PlanningError(
            "bad_request",
            f"{what} has {q.size} joint values; model {pm.model_id} has {pm.nq} joints "
            f"({', '.join(pm.joint_names)})",
        )
    if not np.all(np.isfinite(q)):
        raise PlanningError("bad_request", f"{what} {q.tolist()} has non-finite values")
    lo, hi = pm.limits.lower_rad, pm.limits.upper_rad
    outside = np.flatnonzero((q < lo - 1e-9) | (q > hi + 1e-9))
    if outside.size:
        j = int(outside[0])
        raise PlanningError(
            "bad_request",
            f"{what}: {pm.joint_names[j]} = {q[j]:.4f} rad is outside its limits "
            f"[{lo[j]:.4f}, {hi[j]:.4f}] rad",
        )
    return q


def goal_from_request(request: PlanRequest, pm: PlanningModel) -> Goal:
    """Joint angles, or a :class:`PoseGoal` (position, optional orientation ``[x, y, z, w]``)."""
    goal = request.goal
    if goal.joints is not None:
        return _joints(goal.joints, pm, "goal joints")
    position = np.asarray(goal.position, dtype=float)
    if not np.all(np.isfinite(position)):
        raise PlanningError("bad_request", f"goal position {position.tolist()} is not finite")
    orientation = goal.extra.get("orientation")
    if orientation is None:
        return PoseGoal(position)
    quat = np.asarray(orientation, dtype=float)
    if quat.shape != (4,) or not np.all(np.isfinite(quat)) or np.linalg.norm(quat) < 1e-9:
        raise PlanningError(
            "bad_request",
            f"goal orientation must be a quaternion [x, y, z, w], got {orientation!r}",
        )
    import pinocchio as pin

    x, y, z, w = quat / np.linalg.norm(quat)
    return PoseGoal(position, pin.Quaternion(w, x, y, z).matrix())


@dataclass(frozen=True)
class PlannedMotion:
    """A planned, timed motion as arrays: samples at ``t_s`` (N,) s of ``q`` (N, n) rad,
    ``v`` rad/s and ``a`` rad/s², with the reply's ``stats``. :meth:`trajectory` is the
    ``Trajectory`` message; the service encodes the arrays directly
    (:func:`services.planner.reply.encode_planned`): a plan has hundreds of points."""

    model_id: str
    joint_names: tuple[str, ...]
    t_s: _Array
    q: _Array
    v: _Array
    a: _Array
    stats: dict[str, Any]

    def trajectory(self, stats: Mapping[str, Any] | None = None) -> Trajectory:
        """The message (``stats``: instead of the plan's own)."""
        # One tolist() per array, not per sample.
        points = TrajectoryPoint.many(
            self.t_s.tolist(), self.q.tolist(), self.v.tolist(), self.a.tolist()
        )
        return Trajectory(
            model_id=self.model_id,
            joint_names=self.joint_names,
            points=points,
            stats=self.stats if stats is None else stats,
        )


def plan_motion(
    pm: PlanningModel,
    checker: CollisionChecker,
    q_start: Any,
    goal: Goal,
    options: PlanOptions,
    *,
    ik_seed: Any = None,
) -> Trajectory:
    """Plan and time a motion; the reply ``Trajectory`` carries ``pm.model_id`` and stats."""
    return plan_motion_arrays(pm, checker, q_start, goal, options, ik_seed=ik_seed).trajectory()


def plan_motion_arrays(
    pm: PlanningModel,
    checker: CollisionChecker,
    q_start: Any,
    goal: Goal,
    options: PlanOptions,
    *,
    ik_seed: Any = None,
) -> PlannedMotion:
    """:func:`plan_motion`, as arrays."""
    start = _joints(q_start, pm, "start")
    escape = None
    if not checker.is_valid(start):
        # Inside the padding: move out of it first (or, where nothing near clears it, hold
        # the near pairs to their start distances throughout); a start in contact is refused.
        rest = None if pm.rest_pose_rad is None else np.array(pm.rest_pose_rad)
        toward = start if isinstance(goal, PoseGoal) else _joints(goal, pm, "goal joints")
        checker, escape = leave_padding(checker, start, toward, seed=options.seed, rest_pose=rest)
    t0 = time.perf_counter()
    if isinstance(goal, PoseGoal):
        first_guess = start if ik_seed is None else _joints(ik_seed, pm, "seed")
        q_goal = solve_goal(pm, goal, first_guess, seed=options.seed, checker=checker)
    else:
        q_goal = _joints(goal, pm, "goal joints")
        if not checker.is_valid(q_goal):
            raise PlanningError(
                "goal_in_collision",
                f"goal {np.round(q_goal, 4).tolist()} is in collision: "
                + "; ".join(checker.contacts(q_goal)[:3]),
            )
    ik_time = time.perf_counter() - t0
    escaped = escape is not None and escape.q is not None
    path = plan_path(
        checker,
        escape.q if escape is not None and escape.q is not None else start,
        q_goal,
        planner=options.planner,
        timeout_s=options.timeout_s,
        seed=options.seed,
        roadmap=options.roadmap,
    )
    waypoints = path.waypoints
    if escaped:
        waypoints = np.vstack([start, waypoints])
    timed = time_path(
        pm,
        waypoints,
        checker=checker,
        payload_kg=options.payload_kg,
        dt_s=options.dt_s,
        torque_limit_ratio=options.torque_limit_ratio,
        rest_at=(1,) if escaped else (),
    )
    stats = {
        "planner": path.planner,
        "seed": options.seed,
        "ik_time_s": ik_time,
        "planning_time_s": path.planning_time_s,
        "timing_time_s": timed.stats["timing_time_s"],
        "waypoints": len(waypoints),
        "stops": timed.stops,
        "path_length_rad": float(np.sum(np.linalg.norm(np.diff(waypoints, axis=0), axis=1))),
        "duration_s": timed.duration_s,
        "time_scale": timed.time_scale,
        "max_torque_ratio": timed.max_torque_ratio,
        "payload_kg": options.payload_kg,
        "padding_m": options.collision.padding_m,
        "goal_joints": q_goal.tolist(),
        "path": waypoints.tolist(),
    }
    if escape is not None:
        stats["escape"] = {
            "to": None if escape.q is None else escape.q.tolist(),
            "near": [{"pair": name, "distance_m": d} for name, d in escape.pairs],
        }
    return PlannedMotion(pm.model_id, pm.joint_names, timed.t_s, timed.q, timed.v, timed.a, stats)
