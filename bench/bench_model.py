"""Whole-model benchmark (issue 3): URDF, pinocchio model, geometry, SRDF and info, 6-DoF.

Times ``build_complete_model`` (goal <= 100 ms) and each phase on its own, for a folding
6-DoF arm and the paper's straight example-A arm. Each figure is the median and the best of
``--repeat`` runs after one warm-up (caches of the catalogue and of the part XML).

Run: ``python bench/bench_model.py [--repeat 20]``.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from common.model.dh_sequence import dh_to_sequence, sequence_to_dh
from common.model.dynamics import torque_margins
from common.model.limits import arm_limits, limits_to_yaml
from common.model.model import build_complete_model
from common.model.model_info import reach_m
from common.model.robot import build_robot
from common.model.sequence import parse_sequence
from common.model.srdf import collision_matrix, srdf_xml

ARMS = (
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


if __name__ == "__main__":
    main()
