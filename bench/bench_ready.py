"""How long until a system is ready, and how long a plug takes to be acknowledged and ready.

``moirs up`` runs as a subprocess (a free loopback port); a client waits for every service to
be ready on the chain's model (their status keys), then plugs and unplugs modules as queries
(``sim/plug``, ``sim/unplug``: the simulator's Ack names the new model id) and waits for the
system to be ready on each new model. Prints the figures, with the load average.

    python bench/bench_ready.py --rounds 5 [--only sim,discovery,modelgen]
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from moirs.harness import UpProcess


def _ms(values: list[float]) -> str:
    if not values:
        return "-"
    return f"median {statistics.median(values) * 1e3:.0f} ms, max {max(values) * 1e3:.0f} ms"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=5, help="plug/unplug rounds (default 5)")
    parser.add_argument(
        "--only", default="sim,discovery,modelgen", help="services to run (default: %(default)s)"
    )
    args = parser.parse_args()
    only = tuple(s for s in args.only.split(",") if s)
    load0 = os.getloadavg()[0]
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.monotonic()
        up = UpProcess(Path(tmp), only=only, record=Path(tmp) / "run.mcap", capture=True)
        try:
            up.wait_ready(timeout_s=300)
            first_ready_s = time.monotonic() - t0
            acks, readies = [], []
            for _ in range(args.rounds):
                for send in (lambda: up.plug("L1"), lambda: up.unplug(4)):
                    t = time.monotonic()
                    ack = send()
                    acks.append(time.monotonic() - t)
                    up.wait_ready(timeout_s=120, model_id=ack.details["model_id"])
                    readies.append(time.monotonic() - t)
            t = time.monotonic()
            code, output = up.stop()
            stop_s = time.monotonic() - t
        finally:
            up.close()
    load1 = os.getloadavg()[0]
    print(f"load average {load0:.1f} at the start, {load1:.1f} at the end; services {only}")
    print(f"moirs up start to every service ready: {first_ready_s:.1f} s")
    print(f"plug/unplug as a query, until its Ack: {_ms(acks)} ({len(acks)} commands)")
    print(f"command sent until every service ready on the new model: {_ms(readies)}")
    finished = [line for line in output.splitlines() if "recorder finished" in line]
    print(f"clean stop (Ctrl-C to exit {code}): {stop_s:.1f} s; {finished[0] if finished else ''}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
