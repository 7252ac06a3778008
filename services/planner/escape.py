"""Moving out of the padding: a start closer than the padding to something, but not touching.

Such a start is real (an arm powers up where it is, and the padding is ours, not the
hardware's), so it is not an error: the plan begins with one straight *escape* motion to a
configuration clear of every padding, and is planned from there as usual. Along the escape
the *near* pairs (those inside their padding at the start) are checked against their own
start distance instead of the padding: the certified motion check, with the padding of each
near pair set to its start distance minus ``NEAR_SLACK_M`` and a resolution of
``ESCAPE_RESOLUTION_M``, guarantees that no near distance drops more than ``NEAR_SLACK_M +
ESCAPE_RESOLUTION_M / 2`` (0.7 mm) below its start value until the padding is cleared; every
other pair keeps its padding as in any motion. (MoveIt's start-state repair moves the start;
this one is certified, and the arm really makes the move.)

A start in contact (a pair at distance <= 0) is refused with ``start_in_collision``, naming
the pairs and pointing at the rest pose (``model/info`` ``clearance.rest_pose_rad``) when the
model has one.

Escape candidates are tried nearest first: along the straight line to the goal, then along
directions drawn from the request's seed, at growing joint-space radii. The first that is
clear of the padding and reachable by a certified escape motion wins: deterministic.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from common.fabric.exceptions import PlanningError
from services.planner.collision import CollisionChecker

__all__ = ["ESCAPE_RESOLUTION_M", "NEAR_SLACK_M", "Escape", "escape_padding", "leave_padding"]

_Array = NDArray[np.float64]
#: near pairs may end this much below their start distance (so that the start passes its
#: own check), m
NEAR_SLACK_M = 2e-4
#: the escape motion's check resolution, m (its dips below a near pair's start distance are
#: at most half of it)
ESCAPE_RESOLUTION_M = 1e-3
#: joint-space radii of the escape candidates, rad (the largest: about 25 degrees)
RADII_RAD = (0.02, 0.05, 0.1, 0.2, 0.3, 0.45)
#: random directions per radius
DIRECTIONS = 24


@dataclass(frozen=True)
class Escape:
    """The escape motion ``start -> q`` (None: no escape, the near pairs are held for the
    whole plan); the near pairs, as ``(geometry pair "a - b", start distance m)`` and as
    text for people."""

    q: _Array | None
    pairs: tuple[tuple[str, float], ...]
    near: tuple[str, ...]


def _refuse(checker: CollisionChecker, start: _Array, what: str, rest: _Array | None) -> str:
    text = f"start {np.round(start, 4).tolist()} is {what}"
    if rest is not None:
        deg = ", ".join(f"{v:.1f}" for v in np.degrees(rest))
        text += (
            f"; the way out is the arm's rest pose [{deg}] deg (model/info clearance."
            "rest_pose_rad): move it there by hand, or power it up there"
        )
    else:
        text += "; move the arm clear by hand (moirs info shows where it is clear)"
    return text


def _near_pairs(
    checker: CollisionChecker, start: _Array, rest_pose: _Array | None
) -> list[tuple[int, float]]:
    """The pairs inside their padding at ``start``; ``start_in_collision`` if one touches."""
    near = checker.near(start)
    contact = [(k, d) for k, d in near if d <= 0.0]
    if contact:
        parts = "; ".join(checker.describe(k, d) for k, d in contact[:3])
        what = f"in contact: {parts}"
        raise PlanningError("start_in_collision", _refuse(checker, start, what, rest_pose))
    return near


def _held(checker: CollisionChecker, near: list[tuple[int, float]]) -> CollisionChecker:
    return checker.relaxed({k: d - NEAR_SLACK_M for k, d in near}, ESCAPE_RESOLUTION_M)


def escape_padding(
    checker: CollisionChecker,
    start: _Array,
    toward: _Array,
    *,
    seed: int = 0,
    rest_pose: _Array | None = None,
) -> Escape | None:
    """The escape out of the padding from ``start`` (which the checker finds invalid), or
    None when no candidate clears it; ``start_in_collision`` when a pair is in contact."""
    near = _near_pairs(checker, start, rest_pose)
    held = _held(checker, near)
    names = tuple(checker.describe(k, d) for k, d in near)
    pairs = tuple((checker.pair_name(k), d) for k, d in near)
    rng = np.random.default_rng(seed)
    n = start.size
    goal_way = np.asarray(toward, dtype=float) - start
    length = float(np.linalg.norm(goal_way))
    for radius in RADII_RAD:
        directions = rng.normal(size=(DIRECTIONS, n))
        directions /= np.linalg.norm(directions, axis=1, keepdims=True)
        if length > 1e-9:
            directions = np.vstack([goal_way / length, directions])
        candidates = np.clip(
            start + radius * directions, checker.pm.limits.lower_rad, checker.pm.limits.upper_rad
        )
        # Batched first: only candidates clear of the padding are worth a motion check.
        clear = candidates[checker.clearances(candidates) > 0.0]
        for q in clear:
            if held.motion_valid(start, q):
                return Escape(q, pairs, names)
    return None


def leave_padding(
    checker: CollisionChecker,
    start: _Array,
    toward: _Array,
    *,
    seed: int = 0,
    rest_pose: _Array | None = None,
) -> tuple[CollisionChecker, Escape]:
    """The checker to plan with from ``start`` (inside the padding), and the escape.

    Usually ``(checker, escape)``. When no candidate within ``RADII_RAD[-1]`` clears the
    padding (a pair whose distance no joint changes, such as a casing and the link it
    carries, is inside it everywhere), ``(held, Escape(None, ...))``: a checker that holds
    the near pairs to their start distances (minus ``NEAR_SLACK_M``, at
    ``ESCAPE_RESOLUTION_M``) for the whole plan, goal included, and keeps every other
    padding.
    """
    escape = escape_padding(checker, start, toward, seed=seed, rest_pose=rest_pose)
    if escape is not None:
        return checker, escape
    near = checker.near(start)
    names = tuple(checker.describe(k, d) for k, d in near)
    pairs = tuple((checker.pair_name(k), d) for k, d in near)
    return _held(checker, near), Escape(None, pairs, names)
