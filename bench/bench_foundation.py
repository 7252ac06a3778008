"""Foundation benchmark (issue 2): URDF generation, pinocchio load, FK, CLI cold start.

Prints one line per figure. Run: ``python bench/bench_foundation.py``.
"""

from __future__ import annotations

import statistics
import subprocess
import sys
import time

import numpy as np
import pinocchio as pin

from common.model.catalogue import default_catalogue
from common.model.robot import build_robot, tool_placement
from common.model.sequence import parse_sequence
from common.model.urdf import _part_body, sequence_to_urdf

SIX_DOF = "H1-H4(pivot=90)-H4-L1(pivot=90)-L4(pivot=-45,port=30)-L2(pivot=90)"


def per_call(fn, n: int) -> float:  # type: ignore[no-untyped-def]
    """Median over 5 batches of the mean time per call, in seconds."""
    batches = []
    for _ in range(5):
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        batches.append((time.perf_counter() - t0) / n)
    return statistics.median(batches)


def main() -> None:
    seq = parse_sequence(SIX_DOF)
    t0 = time.perf_counter()
    default_catalogue()
    print(
        f"catalogue load (YAML + inertials, once per process): {(time.perf_counter() - t0) * 1e3:.1f} ms"
    )
    _part_body.cache_clear()
    t0 = time.perf_counter()
    sequence_to_urdf(seq)
    cold = time.perf_counter() - t0
    warm = per_call(lambda: sequence_to_urdf(seq), 500)
    print(
        f"urdf generation 6-DoF: first call {cold * 1e3:.3f} ms (part XML uncached), then {warm * 1e3:.3f} ms (goal <= 2 ms)"
    )
    urdf = sequence_to_urdf(seq)
    load = per_call(lambda: pin.buildModelFromXML(urdf), 50)
    print(f"pinocchio buildModelFromXML 6-DoF: {load * 1e3:.3f} ms")
    robot = build_robot(seq)
    geom = per_call(
        lambda: pin.buildGeomFromUrdfString(robot.model, urdf, pin.GeometryType.COLLISION), 20
    )
    print(f"pinocchio collision geometry 6-DoF: {geom * 1e3:.3f} ms")
    q = np.random.default_rng(0).uniform(-1, 1, robot.nq)
    fk = per_call(lambda: tool_placement(robot, q), 100_000)
    fk_raw = per_call(lambda: pin.forwardKinematics(robot.model, robot.data, q), 100_000)
    print(
        f"FK tool placement (forwardKinematics + updateFramePlacement): {fk * 1e6:.2f} us (goal <= 3 us)"
    )
    print(f"FK pin.forwardKinematics alone: {fk_raw * 1e6:.2f} us")
    runs = []
    for _ in range(5):
        t0 = time.perf_counter()
        subprocess.run(
            [sys.executable, "-m", "moirs", "urdf", "H1-L3(pivot=90,port=45)-L1"],
            check=True,
            capture_output=True,
        )
        runs.append(time.perf_counter() - t0)
    print(
        f"cold start `moirs urdf` (python -m moirs): median {statistics.median(runs):.3f} s (goal <= 0.5 s)"
    )


if __name__ == "__main__":
    main()
