"""The planner's IK: :func:`common.model.algorithm.ik.solve_ik`, with the planner's errors.

The first attempt starts from the start configuration (or the request's ``seed``), so the
solution is usually the nearest one; restarts come from ``options.seed``, so the same
request always gives the same goal. Solutions in collision (the checker's padded
clearance) are rejected and the search goes on. Failures are :class:`PlanningError`:
``unreachable`` with the distance of the best tool placement found, ``goal_in_collision``
naming the contacts of the first rejected solution.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from common.fabric.exceptions import PlanningError
from common.model.algorithm.ik import IKResult, PoseGoal, solve_ik
from services.planner.collision import CollisionChecker
from services.planner.model import TOOL_FRAME, PlanningModel

__all__ = ["PoseGoal", "solve_goal"]

_Array = NDArray[np.float64]


def solve_goal(
    pm: PlanningModel,
    goal: PoseGoal,
    q_start: ArrayLike,
    *,
    seed: int = 0,
    checker: CollisionChecker | None = None,
    tol_m: float = 1e-4,
    tol_rad: float = 1e-3,
) -> _Array:
    """A configuration within the limits (and collision-free, with ``checker``) that puts
    the tool at ``goal``; :class:`PlanningError` otherwise."""
    if goal.rotation is not None and pm.nq < 6:
        raise PlanningError(
            "bad_request",
            f"a pose goal needs 6 or more joints; model {pm.model_id} has {pm.nq}: "
            "give a position goal",
        )
    result = solve_ik(
        pm.model,
        goal,
        q_seed=np.clip(np.asarray(q_start, dtype=float), pm.limits.lower_rad, pm.limits.upper_rad),
        seed=seed,
        frame=TOOL_FRAME,
        tol_m=tol_m,
        tol_rad=tol_rad,
        joint_limits=(pm.limits.lower_rad, pm.limits.upper_rad),
        collision_check=checker.is_valid if checker is not None else None,
    )
    if result.success:
        return result.q
    raise _failure(pm, goal, result, checker)


def _failure(
    pm: PlanningModel, goal: PoseGoal, result: IKResult, checker: CollisionChecker | None
) -> PlanningError:
    if result.rejected and checker is not None:
        contacts = checker.contacts(result.rejected[0])
        return PlanningError(
            "goal_in_collision",
            f"every IK solution for the goal is in collision ({len(result.rejected)} found, "
            f"{result.attempts} attempts); the first: {'; '.join(contacts[:3])}",
        )
    message = (
        f"goal tool position {np.round(goal.position_m, 4).tolist()} m is unreachable for "
        f"model {pm.model_id}: the closest tool position found is "
        f"{result.position_error_m * 1000:.1f} mm away"
    )
    if goal.rotation is not None and math.isfinite(result.orientation_error_rad):
        message += f" with {math.degrees(result.orientation_error_rad):.2f}° of orientation error"
    elif result.attempts == 0:
        message += " (beyond the arm's reach)"
    return PlanningError("unreachable", message + f" (best of {result.attempts} attempts)")
