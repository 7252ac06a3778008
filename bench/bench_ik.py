"""IK benchmark (issue 13's protocol): targets are the tool poses of random collision-free
configurations, each solved from a random start, at 1e-4 m / 1e-3 rad.

Full poses on 6-DoF arms, tool positions on 3-DoF arms; every solution is re-checked by
pinocchio's FK. Then refusals: a pose beyond the reach and poses inside the reach sphere
that the arm cannot take, timed (the goal is <= 50 ms).

Run: ``python bench/bench_ik.py [--targets N] [--seed S]``; prints Markdown tables.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import pinocchio as pin

from common.model.algorithm.ik import PoseGoal, solve_ik
from services.planner.collision import CollisionChecker
from services.planner.model import model_from_sequence

ARMS = (
    "H1-H4(pivot=90)-H4(port=90)-L1-L4(port=90)-L2",
    "H1-H4-H4-L1-L4-L2",
    "H2-H4(pivot=90)-H3(port=90)-L1-L4(pivot=45)-L2",
    "H1-H4(pivot=90)-H4(port=90)-L1-L4(port=90)-L1-L2",
    "H1-L3(pivot=90,port=45)-L1",
    "H4(pivot=75)-H3(pivot=-45)-L1",
)
TOL_M, TOL_RAD = 1e-4, 1e-3


def run_arm(sequence: str, targets: int, seed: int) -> dict[str, object]:
    pm = model_from_sequence(sequence)
    checker = CollisionChecker(pm)
    data = pm.model.createData()
    rng = np.random.default_rng(seed)
    lo, hi = pm.limits.lower_rad, pm.limits.upper_rad
    pose = pm.nq >= 6
    goals: list[tuple[PoseGoal, np.ndarray]] = []
    while len(goals) < targets:
        q = rng.uniform(lo, hi)
        if checker.is_valid(q):
            pin.framesForwardKinematics(pm.model, data, q)
            m = data.oMf[pm.tool_frame_id]
            goal = PoseGoal(m.translation.copy(), m.rotation.copy() if pose else None)
            goals.append((goal, rng.uniform(lo, hi)))
    solve_ik(pm.model, goals[0][0], q_seed=goals[0][1])  # load the compiled loop
    times, solved, attempts = [], 0, []
    for k, (goal, start) in enumerate(goals):
        t0 = time.perf_counter()
        result = solve_ik(pm.model, goal, q_seed=start, seed=k, tol_m=TOL_M, tol_rad=TOL_RAD)
        times.append(time.perf_counter() - t0)
        attempts.append(result.attempts)
        if result.success:
            pin.framesForwardKinematics(pm.model, data, result.q)
            m = data.oMf[pm.tool_frame_id]
            ok = np.linalg.norm(m.translation - goal.position_m) <= TOL_M
            if pose:
                ok &= np.linalg.norm(pin.log3(m.rotation.T @ goal.rotation)) <= TOL_RAD
            solved += bool(ok)
    refusals = []
    for goal in (
        PoseGoal(np.array([3.0, 0.0, 0.3]), np.eye(3) if pose else None),
        PoseGoal(np.array([0.0, 0.0, 0.01]), np.eye(3) if pose else None),
        PoseGoal(np.array([0.0, 0.0, -0.05]), np.diag([1.0, -1.0, -1.0]) if pose else None),
    ):
        t0 = time.perf_counter()
        result = solve_ik(pm.model, goal, q_seed=np.zeros(pm.nq))
        refusals.append((time.perf_counter() - t0, result.success))
    ms = np.array(times) * 1e3
    return {
        "arm": sequence,
        "goal": "pose" if pose else "position",
        "median": float(np.median(ms)),
        "p95": float(np.percentile(ms, 95)),
        "max": float(np.max(ms)),
        "solved": f"{solved}/{targets}",
        "attempts": float(np.mean(attempts)),
        "refusal_max": max(t for t, _ in refusals) * 1e3,
        "refused": sum(not ok for _, ok in refusals),
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--targets", type=int, default=200)
    parser.add_argument("--seed", type=int, default=1)
    args = parser.parse_args()
    print(
        f"# IK benchmark, {platform.machine()}, {time.strftime('%Y-%m-%d %H:%M')}, "
        f"{args.targets} targets per arm, load average {os.getloadavg()[0]:.2f} at the start\n"
    )
    print("| arm | goal | median | p95 | max | solved | mean attempts | unreachable refused in |")
    print("|---|---|---|---|---|---|---|---|")
    for sequence in ARMS:
        r = run_arm(sequence, args.targets, args.seed)
        print(
            f"| `{r['arm']}` | {r['goal']} | {r['median']:.3f} ms | {r['p95']:.3f} ms "
            f"| {r['max']:.2f} ms | {r['solved']} | {r['attempts']:.1f} "
            f"| {r['refused']}/3, ≤ {r['refusal_max']:.1f} ms |"
        )
    print(f"\nload average {os.getloadavg()[0]:.2f} at the end")
    return 0


if __name__ == "__main__":
    sys.exit(main())
