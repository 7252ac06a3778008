"""How fast the ``moirs`` answers that need no work are (issue 24 item 3).

``python bench/bench_cli.py [--runs N]`` runs each command N times as a user does (a fresh
interpreter each time) and prints the median wall time and CPU time (user + system) of the
child, with the load average: on a shared box the CPU time is the figure that does not
depend on the neighbours. A bare ``python -c pass`` is the floor.
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import subprocess
import sys
import time

CASES = {
    "python -c pass (the floor)": [sys.executable, "-c", "pass"],
    "moirs --help": [sys.executable, "-m", "moirs", "--help"],
    "moirs (bare)": [sys.executable, "-m", "moirs"],
    "moirs pln (a typo)": [sys.executable, "-m", "moirs", "pln"],
    "moirs --version": [sys.executable, "-m", "moirs", "--version"],
    "moirs plan --help": [sys.executable, "-m", "moirs", "plan", "--help"],
    "moirs plan, no router": [
        sys.executable,
        "-m",
        "moirs",
        "plan",
        "--joints",
        "0,0,0",
        "--connect",
        "tcp/127.0.0.1:9",
    ],
}


def _one(argv: list[str]) -> tuple[float, float]:
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    subprocess.run(argv, capture_output=True, check=False)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return wall, cpu


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--runs", type=int, default=7)
    args = parser.parse_args()
    print(f"load average at start: {', '.join(f'{x:.1f}' for x in os.getloadavg())}")
    print(f"{'command':32} {'wall median s':>14} {'cpu median s':>13}")
    for name, argv in CASES.items():
        runs = [_one(argv) for _ in range(args.runs)]
        wall = statistics.median(r[0] for r in runs)
        cpu = statistics.median(r[1] for r in runs)
        print(f"{name:32} {wall:14.3f} {cpu:13.3f}")
    print(f"load average at end: {', '.join(f'{x:.1f}' for x in os.getloadavg())}")


if __name__ == "__main__":
    main()
