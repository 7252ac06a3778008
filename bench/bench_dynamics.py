"""Dynamics benchmark (issue 13 item 2): the public API against the raw pinocchio call.

For each arm, times ``gravity_torque``, ``rnea`` and ``mass_matrix`` through a built
:class:`~common.model.algorithm.dynamics.ArmDynamics` (and ``gravity_torque`` through a ``Robot``,
which looks the cached one up), with and without a payload, beside the bare pinocchio
algorithm on a preallocated ``pin.Data``. Goal: public gravity torque <= 4 us for 6 DoF and
within 2x of ``pin.computeGeneralizedGravity``. Each figure is the best of ``--repeat``
rounds of ``--number`` calls, in microseconds per call, after warm-up.

Run: ``python bench/bench_dynamics.py [--number 20000] [--repeat 7]``.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import timeit
from collections.abc import Callable
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np
import pinocchio as pin

from common.model.algorithm.dynamics import (
    arm_dynamics,
    dynamic_model,
    gravity_torque,
    mass_matrix,
    rnea,
)
from common.model.robot import Robot, build_robot
from common.model.sequence import parse_sequence

ARMS = (
    "H1-H4(pivot=90)-H4(port=90)-L1-L4(port=90)-L2",
    "H1-H4(pivot=90)-H4-L4-L1(pivot=90)-L2(pivot=90)",
    "H1-H4(pivot=90)-L4(port=30)",
)
PAYLOAD_KG = 0.5
RAW = "raw pin.computeGeneralizedGravity"
PUBLIC = "gravity_torque(dyn, q)"


def per_call_us(fn: Callable[[], object], number: int, repeat: int) -> tuple[float, float]:
    """(best, median) microseconds per call over ``repeat`` rounds of ``number`` calls."""
    fn()
    rounds = timeit.repeat(fn, number=number, repeat=repeat)
    return min(rounds) / number * 1e6, statistics.median(rounds) / number * 1e6


def cases(robot: Robot) -> dict[str, Callable[[], object]]:
    """The calls to time on one arm, each beside its raw pinocchio counterpart."""
    dyn = arm_dynamics(robot)
    loaded, loaded_data = dynamic_model(robot, PAYLOAD_KG)
    model, data = robot.model, robot.model.createData()
    q = np.random.default_rng(0).uniform(-1.5, 1.5, robot.nq)
    v, a = 0.3 * q, -0.7 * q
    kg = PAYLOAD_KG
    return {
        RAW: lambda: pin.computeGeneralizedGravity(model, data, q),
        PUBLIC: lambda: gravity_torque(dyn, q),
        f"gravity_torque(dyn, q, {kg} kg)": lambda: gravity_torque(dyn, q, kg),
        "gravity_torque(robot, q)  (cached)": lambda: gravity_torque(robot, q),
        f"raw pin.rnea ({kg} kg model)": lambda: pin.rnea(loaded, loaded_data, q, v, a),
        f"rnea(dyn, q, v, a, {kg} kg)": lambda: rnea(dyn, q, v, a, kg),
        "raw pin.crba": lambda: pin.crba(model, data, q),
        "mass_matrix(dyn, q)  (symmetric copy)": lambda: mass_matrix(dyn, q),
    }


def interleaved_ratios(robot: Robot, number: int, rounds: int = 15) -> tuple[float, float]:
    """Median over ``rounds`` of (gravity_torque / raw) with an ArmDynamics and with the
    Robot, each round timing the three calls back to back: the ratio survives a machine
    whose speed drifts between rounds (a shared VM), where separate medians do not."""
    dyn = arm_dynamics(robot)
    model, data = robot.model, robot.model.createData()
    q = np.random.default_rng(0).uniform(-1.5, 1.5, robot.nq)
    calls = (
        lambda: pin.computeGeneralizedGravity(model, data, q),
        lambda: gravity_torque(dyn, q),
        lambda: gravity_torque(robot, q),
    )
    with_dyn, with_robot = [], []
    for _ in range(rounds):
        raw, d, r = (min(timeit.repeat(f, number=number, repeat=3)) for f in calls)
        with_dyn.append(d / raw)
        with_robot.append(r / raw)
    return statistics.median(with_dyn), statistics.median(with_robot)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--number", type=int, default=20000)
    parser.add_argument("--repeat", type=int, default=7)
    args = parser.parse_args()
    for text in ARMS:
        robot = build_robot(parse_sequence(text), geometry=False)
        print(f"\n{text}  ({robot.nq} DoF), us per call: best / median of {args.repeat}")
        results = {}
        for name, fn in cases(robot).items():
            best, med = per_call_us(fn, args.number, args.repeat)
            results[name] = best
            print(f"  {name:<40} {best:6.2f} / {med:6.2f}")
        ratio = results[PUBLIC] / results[RAW]
        print(f"  public gravity torque / raw: {ratio:.2f}x (goal <= 2x, <= 4 us)")
        dyn_ratio, robot_ratio = interleaved_ratios(robot, args.number)
        print(
            f"  median ratio to raw over 15 interleaved rounds: with an ArmDynamics "
            f"{dyn_ratio:.2f}x, with the Robot {robot_ratio:.2f}x (issue 23: <= 1.5x)"
        )
    print("\nbefore (issue 13): gravity_torque copied the model per call, 42-58 us")


if __name__ == "__main__":
    main()
