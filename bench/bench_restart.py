"""How long a service killed by SIGKILL takes to be ready again on the current model.

``moirs up`` runs as a subprocess with ``--spinners`` busy processes beside it; each round
kills one of its services (in turn) with SIGKILL and measures, at a client, the time from
the kill to the service's liveness token back, and to every service ready on the chain's
model again (their status keys): the chaos run's ``ready`` invariant, one kill at a time.
Before each kill it waits until the service's warm spare is waiting for its turn
(:mod:`moirs.standby`); ``--no-spares`` measures the cold restart instead.

    python bench/bench_restart.py --rounds 3 --spinners 2 [--no-spares]
"""

from __future__ import annotations

import argparse
import os
import signal
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from moirs.harness import UpProcess
from tests.chaos_rig import _children
from tests.discovery_rig import Spinners

ARM = "H1-H4(pivot=90)-L4(port=30)"


def _wait(predicate: object, timeout_s: float) -> float | None:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        if predicate():  # type: ignore[operator]
            return time.monotonic() - t0
        time.sleep(0.005)
    return None


def _spare_waiting(up: UpProcess, name: str) -> bool:
    for pid, _ in (c for c in _children(up.process.pid, spares=True) if c[1] == name):
        try:
            if "pipe_read" in Path(f"/proc/{pid}/wchan").read_text():
                return True
        except OSError:
            pass
    return False


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--spinners", type=int, default=2)
    parser.add_argument("--services", default="discovery,modelgen,planner,actuator-bus,record")
    parser.add_argument("--no-spares", action="store_true")
    args = parser.parse_args()
    wanted = args.services.split(",")
    results: dict[str, list[tuple[float | None, float | None]]] = {n: [] for n in wanted}
    with (
        tempfile.TemporaryDirectory() as scratch,
        Spinners(args.spinners),
        UpProcess(
            Path(scratch),
            record=Path(scratch) / "r.mcap",
            extra=["--sequence", ARM, *(["--no-spares"] if args.no_spares else [])],
        ) as up,
    ):
        model = up.wait_ready(timeout_s=180)
        loads = [os.getloadavg()[0]]
        for _ in range(args.rounds):
            for name in wanted:
                pids = [pid for pid, n in _children(up.process.pid) if n == name]
                if not pids:
                    print(f"no {name} child", file=sys.stderr)
                    continue
                if not args.no_spares and _wait(lambda n=name: _spare_waiting(up, n), 60) is None:
                    print(f"no spare of {name} is waiting", file=sys.stderr)
                status_name = {"actuator-bus": "actuator_bus", "record": "recorder"}.get(name, name)
                os.kill(pids[0], signal.SIGKILL)
                gone = _wait(lambda s=status_name: s not in up.board.alive(), 5.0)
                alive = _wait(lambda s=status_name: s in up.board.alive(), 30.0)
                ready = _wait(lambda: up.board.ready_on(up.services) == model, 30.0)
                back = None if alive is None else alive + (gone or 0.0)
                total = None if ready is None or back is None else back + ready
                results[name].append((back, total))
                print(f"{name}: token back {back}, ready {total}", flush=True)
                loads.append(os.getloadavg()[0])
                up.wait_ready(timeout_s=60)
                time.sleep(1.0)  # let the restarted child's first seconds pass
        up.stop()
    spares = "cold restarts" if args.no_spares else "warm spares"
    print(f"load average {min(loads):.1f}-{max(loads):.1f}, {args.spinners} spinners, {spares}")
    for name, rows in results.items():
        backs = [b for b, _ in rows if b is not None]
        totals = [t for _, t in rows if t is not None]
        if not totals:
            print(f"{name:14s} never ready again")
            continue
        print(
            f"{name:14s} token back median {statistics.median(backs):.2f} s, "
            f"ready median {statistics.median(totals):.2f} s, worst {max(totals):.2f} s "
            f"({len(totals)} of {len(rows)})"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
