"""Planner benchmark: random feasible queries in the farm cell, for a 3-DoF and a 6-DoF arm.

For each arm, 100 queries chained from the previous goal: every other goal is given as
joint angles, the others as a tool position (3 DoF) or a full tool pose (6 DoF) of a random
collision-free configuration, so IK is part of the measured time. Measured per query:

- success (a timed trajectory came back);
- plan + timing time: ``plan_motion`` wall time (IK, the direct path, the roadmap or OMPL,
  shortcutting, timing with collision checks of blends, RNEA torque check), with the
  checker (and so its roadmap) kept across the queries of an arm, as the service keeps it;
- duration against toppra's time-optimal parameterization of the same waypoints (a cubic
  spline through them, as toppra needs a smooth path) under the same velocity and
  acceleration limits, without jerk limits.

Run: ``python bench/bench_planner.py [--queries N] [--no-roadmap]``; prints a Markdown table.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import pinocchio as pin
import toppra as ta
import toppra.algorithm as ta_algo
import toppra.constraint as ta_constraint

from common.fabric.exceptions import PlanningError
from common.model.scene import farm_cell_scene
from services.planner.collision import CollisionChecker
from services.planner.ik import PoseGoal
from services.planner.model import PlanningModel, model_from_sequence
from services.planner.motion import PlanOptions, plan_motion

ARMS = ("H1-L3(pivot=90,port=45)-L1", "H1-H4-H4-L1-L4-L2")


def toppra_duration(pm: PlanningModel, waypoints: np.ndarray) -> float:
    """Time-optimal duration along a cubic spline through the waypoints (v and a limits)."""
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
    if trajectory is None:
        raise RuntimeError("toppra failed")
    return float(trajectory.duration)


def random_valid(
    pm: PlanningModel, checker: CollisionChecker, rng: np.random.Generator
) -> np.ndarray:
    while True:
        q = rng.uniform(pm.limits.lower_rad, pm.limits.upper_rad)
        if checker.is_valid(q):
            return q


def run_arm(sequence: str, queries: int, seed: int, roadmap: bool = True) -> dict[str, Any]:
    pm = model_from_sequence(sequence)
    checker = CollisionChecker(pm, farm_cell_scene())
    rng = np.random.default_rng(seed)
    data = pm.model.createData()
    start = random_valid(pm, checker, rng)
    times, ratios, failures, planners, stops = [], [], [], [], []
    for k in range(queries):
        q_goal = random_valid(pm, checker, rng)
        goal: np.ndarray | PoseGoal = q_goal
        if k % 2:
            pin.framesForwardKinematics(pm.model, data, q_goal)
            oMt = data.oMf[pm.tool_frame_id]
            rotation = oMt.rotation.copy() if pm.nq >= 6 else None
            goal = PoseGoal(oMt.translation.copy(), rotation)
        t0 = time.perf_counter()
        try:
            reply = plan_motion(
                pm, checker, start, goal, PlanOptions(seed=k, timeout_s=10.0, roadmap=roadmap)
            )
        except PlanningError as exc:
            failures.append(f"query {k}: {exc.kind}: {exc}")
            continue
        times.append(time.perf_counter() - t0)
        stats = reply.stats or {}
        planners.append(stats["planner"])
        stops.append((stats["stops"], stats["waypoints"] - 2))
        ratios.append(stats["duration_s"] / toppra_duration(pm, np.array(stats["path"])))
        start = np.array(reply.points[-1].q)
    times_ms = np.array(times) * 1e3
    inner = sum(n for _, n in stops)
    return {
        "arm": sequence,
        "success": f"{len(times)}/{queries}",
        "median_ms": float(np.median(times_ms)),
        "p95_ms": float(np.percentile(times_ms, 95)),
        "max_ms": float(np.max(times_ms)),
        "paths": "/".join(
            str(planners.count(kind)) for kind in ("direct", "roadmap", "RRTConnect")
        ),
        "ratio_median": statistics.median(ratios),
        "ratio_p95": float(np.percentile(ratios, 95)),
        "ratio_max": max(ratios),
        "stopped": f"{sum(s for s, _ in stops)}/{inner}",
        "failures": failures,
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--queries", type=int, default=100)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument(
        "--no-roadmap", action="store_true", help="OMPL right after the straight segment"
    )
    args = parser.parse_args()
    ta.setup_logging("WARNING")
    print(
        f"# planner benchmark, {platform.machine()}, {time.strftime('%Y-%m-%d')}, "
        f"{args.queries} queries per arm, farm-cell scene, load average "
        f"{os.getloadavg()[0]:.2f} at the start\n"
    )
    print(
        "| arm | success | plan+timing median | p95 | max | direct/roadmap/OMPL paths | "
        "duration / toppra median | p95 | max | blended waypoints stopped |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    failed = False
    for sequence in ARMS:
        r = run_arm(sequence, args.queries, args.seed, roadmap=not args.no_roadmap)
        print(
            f"| `{r['arm']}` | {r['success']} | {r['median_ms']:.1f} ms | {r['p95_ms']:.1f} ms "
            f"| {r['max_ms']:.0f} ms | {r['paths']} | {r['ratio_median']:.3f} "
            f"| {r['ratio_p95']:.3f} | {r['ratio_max']:.3f} | {r['stopped']} |"
        )
        for line in r["failures"]:
            print(f"  - {line}")
            failed = True
    print(f"\nload average {os.getloadavg()[0]:.2f} at the end")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
