"""Whole-model benchmark (issues 3, 12, 13): URDF, pinocchio model, geometry, SRDF, info.

Times ``build_complete_model`` (goal <= 100 ms) and each phase on its own, for issue 13's
6-DoF arm, a folding 6-DoF arm and the paper's straight example-A arm. Each figure is the
median and the best of ``--repeat`` runs after one warm-up (caches of the catalogue and of
the part XML).

Then issue 12 over ``--arms`` seeded random valid arms (2-6 units, on-grid twists): the
share that moves from its power-up pose to a goal 0.3 rad away on every joint (real model,
planner and collision checker, in process: ``tests/model/test_arm_sweep.py``) or is refused at
assembly with its parts named (goal 100 %), and the extra time of the self-clearance and the
rest pose in the complete model (goal <= 10 ms).

Last, issue 23's cold figure: the first and the second build of issue 13's arm in a fresh
process (the model service builds each new sequence once per process), in 3 fresh
subprocesses.

Run: ``python bench/bench_model.py [--repeat 20] [--arms 100]`` (``--arms 0``: no sweep).
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np

from common.model.algorithm.clearance import SelfCollisionError, power_up
from common.model.algorithm.margins import torque_margins
from common.model.assembly import random_sequence
from common.model.dh_sequence import dh_to_sequence, sequence_to_dh
from common.model.limits import arm_limits, limits_to_yaml
from common.model.model import build_complete_model
from common.model.model_info import reach_m
from common.model.robot import build_robot
from common.model.sequence import parse_sequence
from common.model.srdf import collision_matrix, srdf_xml

ARMS = (
    "H1-H4(pivot=90)-H4(port=90)-L1-L4(port=90)-L2",  # issue 13's 6-DoF arm
    "H1-H4(pivot=90)-H4-L4-L1(pivot=90)-L2(pivot=90)",
    "H2(pivot=90)-H4(pivot=-45)-H4(pivot=-45,port=90)-L2(pivot=90)-L4(port=30)-L1(pivot=90)",
    "H1-H4-H4-L1-L4-L2",
)


def timed(fn: Callable[[], Any], repeat: int) -> tuple[float, float, Any]:
    result = fn()
    runs = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        result = fn()
        runs.append(time.perf_counter() - t0)
    return statistics.median(runs) * 1e3, min(runs) * 1e3, result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=20)
    parser.add_argument("--arms", type=int, default=100, help="random arms for issue 12's figures")
    parser.add_argument("--seed", type=int, default=20261218, help="seed of those arms")
    args = parser.parse_args()
    for text in ARMS:
        seq = parse_sequence(text)
        robot = build_robot(seq)
        med, best, model = timed(lambda s=seq: build_complete_model(s), args.repeat)
        print(f"\n{text}")
        print(
            f"  build_complete_model           median {med:7.2f} ms  best {best:7.2f} ms  (goal <= 100)"
        )
        m = model.collision_matrix
        print(
            f"    collision matrix: {m.reasons()} disabled, {len(m.enabled)} enabled, "
            f"{m.distance_queries} distance queries for {m.samples} samples"
        )
        phases = {
            "URDF + pinocchio model + geometry": lambda s=seq: build_robot(s),
            "SRDF (2000 samples)": lambda r=robot: srdf_xml(r, collision_matrix(r)),
            "clearance + rest pose": lambda r=robot, m=model: power_up(r, m.collision_matrix),
            "torque margins": lambda r=robot: torque_margins(r),
            "DH table (sequence -> DH)": lambda s=seq: sequence_to_dh(s),
            "limits YAML": lambda r=robot: limits_to_yaml(arm_limits(r.kinematics)),
            "reach (1024 samples)": lambda r=robot: reach_m(r),
        }
        for name, fn in phases.items():
            med, best, _ = timed(fn, args.repeat)
            print(f"    {name:<34} median {med:7.2f} ms  best {best:7.2f} ms")
        med, best, _ = timed(
            lambda s=seq: dh_to_sequence(sequence_to_dh(s), continuous=True), args.repeat
        )
        print(f"    {'dh2seq of its own DH table':<34} median {med:7.2f} ms  best {best:7.2f} ms")
    if args.arms > 0:
        sweep(args.arms, args.seed)
    cold()


#: run in a fresh interpreter: import, then two builds of issue 13's arm, timed
_COLD = """
import sys, time
sys.path.insert(0, sys.argv[1])
t0 = time.perf_counter()
from common.model.model import build_complete_model
from common.model.sequence import parse_sequence
t1 = time.perf_counter()
times = []
for _ in range(2):
    t = time.perf_counter()
    build_complete_model(parse_sequence(sys.argv[2]))
    times.append(time.perf_counter() - t)
print((t1 - t0) * 1e3, times[0] * 1e3, times[1] * 1e3)
"""


def cold(runs: int = 3) -> None:
    """Issue 23's cold figure: the first builds in a fresh process, import apart."""
    root = str(Path(__file__).resolve().parents[1])
    print(f"\nfresh process, {ARMS[0]} (issue 23):")
    for run in range(1, runs + 1):
        out = subprocess.run(
            [sys.executable, "-c", _COLD, root, ARMS[0]],
            capture_output=True,
            text=True,
            check=True,
        ).stdout
        imp, first, second = (float(x) for x in out.split())
        print(
            f"  run {run}: first build {first:7.2f} ms, second {second:7.2f} ms  "
            f"(import {imp:.0f} ms)"
        )


def _percentile(values: list[float], p: float) -> float:
    return float(np.percentile(np.array(values), p))


def sweep(count: int, seed: int) -> None:
    """Issue 12's figures over ``count`` seeded random valid arms."""
    from tests.model.test_arm_sweep import move_or_refuse

    rng = np.random.default_rng(seed)
    outcomes: list[str] = []
    extra_ms: dict[str, list[float]] = {"clear": [], "padding": [], "contact": []}
    failures = []
    for k in range(count):
        sequence = random_sequence(rng, (2, 6))
        robot = build_robot(sequence)
        matrix = collision_matrix(robot)
        try:
            t0 = time.perf_counter()
            pose = power_up(robot, matrix)
            extra_ms[pose.zero.state].append((time.perf_counter() - t0) * 1e3)
        except SelfCollisionError:
            pass
        try:
            outcomes.append(move_or_refuse(sequence, seed=k))
        except Exception as exc:  # a failure later than assembly: what the goal forbids
            failures.append(f"{sequence}: {type(exc).__name__}: {exc}")
            outcomes.append("failed")
    ok = sum(o != "failed" for o in outcomes)
    print(f"\nissue 12 over {count} random valid arms (seed {seed}, 2-6 units, on-grid twists):")
    print(
        f"  moved or refused at assembly       {ok}/{count} = {100 * ok / count:.0f} %  (goal 100 %)"
    )
    for state in ("clear", "padding", "contact"):
        n = sum(o == f"moved from {state}" for o in outcomes)
        print(f"    moved, q = 0 {state:<8}            {n}")
    print(f"    refused at assembly               {sum(o.startswith('refused') for o in outcomes)}")
    every = [t for ts in extra_ms.values() for t in ts]
    print(
        f"  clearance + rest pose, extra time  median {statistics.median(every):.2f} ms, "
        f"p95 {_percentile(every, 95):.2f} ms, max {max(every):.2f} ms  (goal <= 10 ms)"
    )
    for state, ts in extra_ms.items():
        if ts:
            print(
                f"    q = 0 {state:<8} ({len(ts):>3} arms)        median {statistics.median(ts):.2f} ms, max {max(ts):.2f} ms"
            )
    for failure in failures:
        print(f"  FAILED {failure}")


if __name__ == "__main__":
    main()
