"""Every valid arm plugs in and moves (issue 12): a seeded sweep, in process.

Seeded random sequences that keep the assembly rules (2-6 units, every twist on the grid)
go the way modelgen and the planner take them: the complete model (URDF, SRDF, limits and
the power-up pose), the planner's model loaded from that URDF/SRDF text, the planner's
collision checker and ``plan_motion``. From the power-up pose, each arm must reach a goal
0.3 rad away on every joint (or 0.15 rad, where no such goal is free), or be refused at
assembly with a reason that names its parts. Nothing may fail later than assembly.

The same path through processes (discovery, modelgen, planner and bus, with the simulator)
is ``tests/model/test_arm_sweep_system.py``, on 6 arms.
"""

from __future__ import annotations

import itertools
import re

import numpy as np
import pytest

from common.model.algorithm.clearance import SelfCollisionError
from common.model.assembly import random_sequence
from common.model.model import CompleteModel, build_complete_model
from common.model.sequence import Sequence, format_sequence, parse_sequence
from services.planner.collision import CollisionChecker
from services.planner.model import PlanningModel, load_model
from services.planner.motion import PlanOptions, plan_motion
from tests.model.test_clearance import ISSUE_ARMS

SWEEP_SEED = 20261215
SWEEP_ARMS = 60
STEPS_RAD = (0.3, 0.15)
#: a refusal names a module and a part: "module 3's actuator passes 37 mm into ..."
PART_RE = re.compile(r"module \d+'s (twist unit|input casing|actuator|output casing|link)")


def nearby_goal(pm: PlanningModel, checker: CollisionChecker, start: np.ndarray) -> np.ndarray:
    """The first free goal ``start ± step`` on every joint, sign patterns in a fixed order."""
    for step in STEPS_RAD:
        for signs in itertools.product((1.0, -1.0), repeat=len(start)):
            goal = np.clip(start + step * np.array(signs), pm.limits.lower_rad, pm.limits.upper_rad)
            if checker.is_valid(goal):
                return goal
    raise AssertionError(f"no free goal within {STEPS_RAD[-1]} rad of {start.tolist()}")


def move_or_refuse(sequence: Sequence, seed: int) -> str:
    """``"moved from <q = 0's state>"`` or ``"refused: ..."``; anything else raises (a
    failure after assembly)."""
    try:
        model: CompleteModel = build_complete_model(sequence)
    except SelfCollisionError as exc:
        assert PART_RE.search(str(exc)), f"refusal names no part: {exc}"
        return f"refused: {exc}"
    pm = load_model(model.urdf, model.model_id, model.srdf, model.limits_yaml)
    checker = CollisionChecker(pm)
    start = np.array(model.power_up.q_rad)
    # The power-up pose is where the planner can start: clear of the padding.
    assert checker.is_valid(start), checker.contacts(start)
    goal = nearby_goal(pm, checker, start)
    trajectory = plan_motion(pm, checker, start, goal, PlanOptions(seed=seed, timeout_s=10.0))
    np.testing.assert_allclose(trajectory.points[0].q, start, atol=1e-9)
    np.testing.assert_allclose(trajectory.points[-1].q, goal, atol=1e-6)
    return f"moved from {model.power_up.zero.state}"


def sweep_sequences(seed: int = SWEEP_SEED, count: int = SWEEP_ARMS) -> list[Sequence]:
    rng = np.random.default_rng(seed)
    return [random_sequence(rng, (2, 6)) for _ in range(count)]


def test_every_random_valid_arm_moves_or_is_refused_at_assembly() -> None:
    outcomes = {}
    for k, sequence in enumerate(sweep_sequences()):
        outcomes[format_sequence(sequence)] = move_or_refuse(sequence, seed=k)
    assert len(outcomes) == SWEEP_ARMS  # 60 different arms
    assert sorted({len(parse_sequence(s).units) for s in outcomes}) == [2, 3, 4, 5, 6]
    moved = [o for o in outcomes.values() if o.startswith("moved")]
    # Not a vacuous sweep: most arms are clear at q = 0, some start from their rest pose.
    assert len(moved) >= SWEEP_ARMS // 2, outcomes
    assert moved.count("moved from clear") < len(moved) - 3, outcomes


@pytest.mark.parametrize("text", list(ISSUE_ARMS))
def test_issue_arms_move_from_their_power_up_pose(text: str) -> None:
    assert move_or_refuse(parse_sequence(text), seed=1) == f"moved from {ISSUE_ARMS[text][0]}"
