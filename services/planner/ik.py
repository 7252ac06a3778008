"""Inverse kinematics: damped least squares with joint limits and seeded random restarts.

Goals are a tool position (any arm; the only choice below 6 DoF) or a full tool pose (6 DoF or
more). The first attempt starts from the start configuration, so the solution found is
usually the nearest one; the restarts start from configurations drawn from a generator
seeded with the request's seed, so the same request always gives the same answer.

Solutions outside the limits cannot occur (every step is clamped); solutions in collision are
rejected and the search goes on. When no attempt converges, :class:`PlanningError` of kind
``unreachable`` says how far the goal is from the best tool placement found.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike, NDArray

from common.fabric.exceptions import PlanningError
from services.planner.collision import CollisionChecker
from services.planner.model import PlanningModel

__all__ = ["IKOptions", "PoseGoal", "solve_ik"]

_Array = NDArray[np.float64]


@dataclass(frozen=True)
class PoseGoal:
    """Tool position (m, base frame) and, optionally, orientation (``oMtool`` rotation)."""

    position_m: _Array
    rotation: _Array | None = None


@dataclass(frozen=True)
class IKOptions:
    """Tolerances (m, rad), damping, iterations per attempt and the number of restarts."""

    position_tol_m: float = 1e-4
    orientation_tol_rad: float = 1e-3
    damping: float = 1e-3
    max_iterations: int = 150
    restarts: int = 40


def _error(pm: PlanningModel, data: pin.Data, q: _Array, goal: PoseGoal) -> _Array:
    """Goal error in the base frame: position, then (pose goals) the rotation's log."""
    pin.framesForwardKinematics(pm.model, data, q)
    oMt = data.oMf[pm.tool_frame_id]
    position_error = goal.position_m - oMt.translation
    if goal.rotation is None:
        return position_error
    rotation_error = oMt.rotation @ pin.log3(oMt.rotation.T @ goal.rotation)
    return np.concatenate([position_error, rotation_error])


def _descend(
    pm: PlanningModel, data: pin.Data, q0: _Array, goal: PoseGoal, opt: IKOptions
) -> tuple[_Array, _Array]:
    """One damped-least-squares descent from ``q0``; returns (q, final error)."""
    lo, hi = pm.limits.lower_rad, pm.limits.upper_rad
    q = np.clip(q0, lo, hi)
    rows = 3 if goal.rotation is None else 6
    err = _error(pm, data, q, goal)
    for _ in range(opt.max_iterations):
        if _converged(err, opt):
            break
        pin.computeJointJacobians(pm.model, data, q)
        jac = pin.getFrameJacobian(
            pm.model, data, pm.tool_frame_id, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
        )[:rows]
        # Damping grows near singularities (large error, small progress) only through lambda².
        lam2 = opt.damping + 1e-2 * float(err @ err)
        dq = jac.T @ np.linalg.solve(jac @ jac.T + lam2 * np.eye(rows), err)
        q = np.clip(q + dq, lo, hi)
        err = _error(pm, data, q, goal)
    return q, err


def _converged(err: _Array, opt: IKOptions) -> bool:
    if np.linalg.norm(err[:3]) > opt.position_tol_m:
        return False
    return err.size == 3 or bool(np.linalg.norm(err[3:]) <= opt.orientation_tol_rad)


def solve_ik(
    pm: PlanningModel,
    goal: PoseGoal,
    q_start: ArrayLike,
    *,
    seed: int = 0,
    checker: CollisionChecker | None = None,
    options: IKOptions | None = None,
) -> _Array:
    """A collision-free configuration that puts the tool at ``goal``.

    Raises :class:`PlanningError` ``unreachable`` (with the remaining distance) when no attempt
    converges, or ``goal_in_collision`` when every solution found is in collision.
    """
    opt = options or IKOptions()
    if goal.rotation is not None and pm.nq < 6:
        raise PlanningError(
            "bad_request",
            f"a pose goal needs 6 or more joints; model {pm.model_id} has {pm.nq}: "
            "give a position goal",
        )
    data = pm.model.createData()
    rng = np.random.default_rng(seed)
    lo, hi = pm.limits.lower_rad, pm.limits.upper_rad
    start = np.asarray(q_start, dtype=float)
    best_err: _Array | None = None
    in_collision: list[_Array] = []
    for attempt in range(opt.restarts + 1):
        q0 = start if attempt == 0 else rng.uniform(lo, hi)
        q, err = _descend(pm, data, q0, goal, opt)
        if best_err is None or np.linalg.norm(err) < np.linalg.norm(best_err):
            best_err = err
        if not _converged(err, opt):
            continue
        if checker is None or checker.is_valid(q):
            return q
        in_collision.append(q)
    if in_collision:
        contacts = checker.contacts(in_collision[0]) if checker is not None else []
        raise PlanningError(
            "goal_in_collision",
            f"every IK solution for the goal is in collision ({len(in_collision)} found, "
            f"{opt.restarts + 1} attempts); the first: {'; '.join(contacts[:3])}",
        )
    assert best_err is not None
    message = (
        f"goal tool position {np.round(goal.position_m, 4).tolist()} m is unreachable: the "
        f"closest tool position found is {np.linalg.norm(best_err[:3]) * 1000:.1f} mm away"
    )
    if goal.rotation is not None:
        message += f" with {np.degrees(np.linalg.norm(best_err[3:])):.2f}° of orientation error"
    raise PlanningError("unreachable", message + f" (best of {opt.restarts + 1} attempts)")
