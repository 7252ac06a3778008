"""Trajectory quality does not pay for speed (issue 23): every query of the benchmark's kind
succeeds, and each trajectory is at most 1.2x as long as toppra's time-optimal one along the
same waypoints (velocity and acceleration limits; ours also limits jerk) at the median, and
never more than 1.25x: toppra does not limit jerk, and on a short motion the jerk-limited
ramps alone cost up to a quarter more (1.225 at worst in these queries, 1.197 over the
benchmark's 100; docs/benchmarks.md)."""

from __future__ import annotations

import numpy as np
import pytest
import toppra as ta
import toppra.algorithm as ta_algo
import toppra.constraint as ta_constraint

from common.model.scene import farm_cell_scene
from services.planner.collision import CollisionChecker
from services.planner.model import PlanningModel, model_from_sequence
from services.planner.motion import PlanOptions, plan_motion

#: the benchmark's arms (bench/bench_planner.py)
ARMS = ("H1-L3(pivot=90,port=45)-L1", "H1-H4-H4-L1-L4-L2")
QUERIES = 12
MEDIAN_RATIO = 1.2
MAX_RATIO = 1.25


def toppra_duration(pm: PlanningModel, waypoints: np.ndarray) -> float:
    """Time-optimal duration along a cubic spline through the waypoints (as the benchmark)."""
    chord = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(waypoints, axis=0), axis=1))])
    path = ta.SplineInterpolator(chord / chord[-1], waypoints, bc_type="clamped")
    v, a = pm.limits.velocity_rad_s, pm.limits.acceleration_rad_s2
    constraints = [
        ta_constraint.JointVelocityConstraint(np.c_[-v, v]),
        ta_constraint.JointAccelerationConstraint(np.c_[-a, a]),
    ]
    instance = ta_algo.TOPPRA(
        constraints, path, gridpoints=np.linspace(0, 1, 401), parametrizer="ParametrizeConstAccel"
    )
    trajectory = instance.compute_trajectory(0.0, 0.0)
    assert trajectory is not None, "toppra failed on a planned path"
    return float(trajectory.duration)


@pytest.mark.parametrize("sequence", ARMS)
def test_farm_cell_plans_all_succeed_within_1_2x_toppra(sequence: str) -> None:
    ta.setup_logging("WARNING")
    pm = model_from_sequence(sequence)
    checker = CollisionChecker(pm, farm_cell_scene())
    rng = np.random.default_rng(1)
    valid = []
    while len(valid) < QUERIES + 1:
        q = rng.uniform(pm.limits.lower_rad, pm.limits.upper_rad)
        if checker.is_valid(q):
            valid.append(q)
    ratios, planners = [], set()
    for k in range(QUERIES):  # chained, as the arm moves: each start is the last goal
        reply = plan_motion(
            pm, checker, valid[k], valid[k + 1], PlanOptions(seed=k, timeout_s=30.0)
        )
        stats = reply.stats or {}
        planners.add(stats["planner"])
        ratios.append(stats["duration_s"] / toppra_duration(pm, np.array(stats["path"])))
        assert np.allclose(reply.points[-1].q, valid[k + 1])
    assert len(ratios) == QUERIES  # every query planned (a failure raises PlanningError)
    assert float(np.median(ratios)) <= MEDIAN_RATIO, f"duration / toppra {ratios}"
    assert max(ratios) <= MAX_RATIO, f"duration / toppra up to {max(ratios):.3f}"
    assert planners - {"direct"}, "no query needed the roadmap or OMPL: the test is too easy"
