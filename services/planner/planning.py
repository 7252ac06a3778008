"""Joint-space path planning with OMPL (2.x, nanobind bindings).

The state space is a ``RealVectorStateSpace`` bounded by the joint limits; a state is valid
when :meth:`CollisionChecker.is_valid` says so, and a motion when
:meth:`CollisionChecker.motion_valid` does (certified bisection, not OMPL's fixed-step
discrete check). Before OMPL runs, the straight segment from start to goal is tried (in an
uncluttered cell most queries end there), then the checker's lazy roadmap
(:mod:`services.planner.roadmap`), which solves most of the rest in milliseconds.

OMPL draws every random number from generators seeded from one global seed. Setting it with
``ompl.util.RNG.setSeed`` before the planner and the simplifier are made makes a run
repeatable (OMPL logs an error when it is set a second time in a process, yet it does
re-seed; we silence OMPL's log). The path is then simplified by greedy shortcutting
(:func:`shortcut`), which is deterministic and bounded by the number of waypoints, not by a
clock, so that machine speed does not change the result either.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from ompl import base as ob
from ompl import geometric as og
from ompl import util as ou

from common.fabric.exceptions import PlanningError
from services.planner.collision import CollisionChecker
from services.planner.roadmap import roadmap_of

__all__ = ["PLANNERS", "PathResult", "plan_path", "shortcut"]

_Array = NDArray[np.float64]
#: planners selectable by name (OMPL's class names); RRTConnect is the default
PLANNERS = ("RRTConnect", "RRT", "RRTstar", "PRM", "KPIECE1", "BKPIECE1", "LBKPIECE1", "BITstar")

#: longest tree edge per joint beyond the first, rad. Measured in the farm cell: a long edge
#: costs a long motion check that often fails; a short one many tree steps. The best range
#: was about 1 rad for 3 joints and 3 rad for 6 (OMPL's default, a fifth of the diagonal,
#: is 2 and 2.9 rad): 0.6 (n - 1) rad fits both.
RANGE_PER_JOINT_RAD = 0.6

ou.setLogLevel(ou.LOG_NONE)


@dataclass(frozen=True)
class PathResult:
    """A collision-free joint-space polyline (waypoints, rad) and how it was found."""

    waypoints: _Array
    planner: str
    planning_time_s: float


class _MotionValidator(ob.MotionValidator):
    def __init__(self, si: ob.SpaceInformation, checker: CollisionChecker, n: int) -> None:
        super().__init__(si)
        self._checker = checker
        self._n = n

    def checkMotion(self, s1: ob.State, s2: ob.State, *args: object) -> bool:
        a = np.array([s1[i] for i in range(self._n)])
        b = np.array([s2[i] for i in range(self._n)])
        return self._checker.motion_valid(a, b)


def _solve_ompl(
    checker: CollisionChecker,
    q_start: _Array,
    q_goal: _Array,
    planner_name: str,
    timeout_s: float,
    seed: int,
) -> _Array:
    n = q_start.size
    limits = checker.pm.limits
    space = ob.RealVectorStateSpace(n)
    bounds = ob.RealVectorBounds(n)
    for i in range(n):
        bounds.setLow(i, float(limits.lower_rad[i]))
        bounds.setHigh(i, float(limits.upper_rad[i]))
    space.setBounds(bounds)
    si = ob.SpaceInformation(space)
    # OMPL samples and interpolates inside the bounds (the joint limits): the clearance is
    # the whole check.
    si.setStateValidityChecker(
        lambda s: checker.clearance(np.array([s[i] for i in range(n)]), exact_below_m=0.0) > 0.0
    )
    validator = _MotionValidator(si, checker, n)
    si.setMotionValidator(validator)
    si.setup()
    # OMPL 0 means "pick a random seed"; keep the request's seed space >= 1.
    ou.RNG.setSeed(int(seed) + 1)
    setup = og.SimpleSetup(si)
    start, goal = space.allocState(), space.allocState()
    for i in range(n):
        start[i], goal[i] = float(q_start[i]), float(q_goal[i])
    setup.setStartAndGoalStates(start, goal)
    planner = getattr(og, planner_name)(si)
    if hasattr(planner, "setRange"):
        planner.setRange(RANGE_PER_JOINT_RAD * max(n - 1, 1))
    setup.setPlanner(planner)
    status = setup.solve(timeout_s)
    if not setup.haveExactSolutionPath():
        raise PlanningError(
            "timeout",
            f"{planner_name} found no collision-free path within {timeout_s} s ({status})",
        )
    path = setup.getSolutionPath()
    return np.array([[path.getState(k)[i] for i in range(n)] for k in range(path.getStateCount())])


def shortcut(checker: CollisionChecker, waypoints: _Array) -> _Array:
    """Greedy shortcutting: from each kept waypoint, jump to the farthest one in plain sight.

    Deterministic, and at most quadratic in the (small) number of waypoints.
    """
    kept, i, last = [waypoints[0]], 0, len(waypoints) - 1
    while i < last:
        j = last
        while j > i + 1 and not checker.motion_valid(waypoints[i], waypoints[j]):
            j -= 1
        kept.append(waypoints[j])
        i = j
    return np.array(kept)


def plan_path(
    checker: CollisionChecker,
    q_start: _Array,
    q_goal: _Array,
    *,
    planner: str = "RRTConnect",
    timeout_s: float = 1.0,
    seed: int = 0,
    roadmap: bool = True,
) -> PathResult:
    """A collision-free path from ``q_start`` to ``q_goal`` (both must be valid).

    The straight segment, else (with ``roadmap``) the checker's roadmap, else OMPL.
    """
    if planner not in PLANNERS:
        raise PlanningError(
            "bad_request", f"planner {planner!r} is not one of {', '.join(PLANNERS)}"
        )
    t0 = time.perf_counter()
    if checker.motion_valid(q_start, q_goal):
        waypoints = np.array([q_start, q_goal])
        used = "direct"
    elif roadmap and (via := roadmap_of(checker).path(checker, q_start, q_goal)) is not None:
        waypoints = shortcut(checker, via)
        used = "roadmap"
    else:
        waypoints = shortcut(
            checker, _solve_ompl(checker, q_start, q_goal, planner, timeout_s, seed)
        )
        # OMPL's states are doubles already; pin the ends to the exact inputs.
        waypoints[0], waypoints[-1] = q_start, q_goal
        used = planner
    return PathResult(waypoints, used, time.perf_counter() - t0)
