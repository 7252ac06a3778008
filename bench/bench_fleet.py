"""A fleet of simulated cells on one computer (issue 22 item 4): ``moirs up --fleet N``.

For each N of ``--cells``: one ``moirs up --fleet N --no-record`` (one router, N cells, each
under its own robot name with its own simulator, discovery, modelgen, planner and bus at
``--hz``), a client session on its router, every cell ready; then each cell moves back and
forth for ``--seconds`` through the planner (``planner/plan`` with ``execute: true``, between
two joint goals ±0.3 rad about its power-up pose, each from the last, waiting for the bus to
say the motion ended). The buses run at their default 100 Hz. It reports, per N:

- plans sent, answered, executed, motions done (goal: every plan answered, every motion done);
- the buses' missed cycles and lateness p50/p99 since bring-up (their ``service/actuator_bus``
  status; goal: 0 missed);
- RSS per process at the start of the motions, a fifth into them and at their end (goal: flat
  after the first fifth, when the first motions have allocated what they keep), and CPU per process
  kind (% of one core, summed over the cells) and the load average;
- whether N holds, and the largest N that held.

Run: ``python bench/bench_fleet.py [--cells 2 4 8] [--seconds 300] [--sequence SEQ]
[--spinners K]``.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from bench.bench_cpu import children_of, cpu_seconds, name_of, rss_mb  # noqa: E402
from common.fabric import keys  # noqa: E402
from common.fabric.exceptions import MoirsError  # noqa: E402
from common.fabric.messages import PlanRequest, Trajectory  # noqa: E402
from common.fabric.service import ReplyError, request  # noqa: E402
from moirs.commands.up import DEFAULT_SEQUENCE  # noqa: E402
from moirs.harness import UpProcess, get_bytes  # noqa: E402
from services.actuator_bus.client import MotionWatch  # noqa: E402

ROBOT = "cell"
AMPLITUDE_RAD = 0.3
#: RSS may grow this much over the motions and still count as flat (allocator noise)
RSS_FLAT_MB = 10.0


@dataclass
class Tally:
    """One cell's motions."""

    sent: int = 0
    answered: int = 0
    executed: int = 0
    done: int = 0
    round_trip_ms: list[float] = field(default_factory=list)
    problems: list[str] = field(default_factory=list)


def _position(fleet: UpProcess, robot: str) -> np.ndarray:
    """The arm's measured pose: the newest joint state, waited for."""
    got: list[np.ndarray] = []
    ready = threading.Event()

    def on_state(sample: Any) -> None:
        got.append(np.array(json.loads(sample.payload.to_bytes())["position"]))
        ready.set()

    sub = fleet.session.declare_subscriber(keys.bus_joint_states(robot), on_state)
    try:
        if not ready.wait(30):
            raise RuntimeError(f"{robot}: no joint state in 30 s")
        return got[-1]
    finally:
        sub.undeclare()


def two_goals(sequence: str, q0: np.ndarray) -> list[np.ndarray]:
    """``q0 ± AMPLITUDE_RAD`` on every joint, in the first sign pattern where both are free of
    collision (the planner's own checker on the real model)."""
    from common.model.model import build_complete_model
    from common.model.sequence import parse_sequence
    from services.planner.collision import CollisionChecker
    from services.planner.model import load_model

    model = build_complete_model(parse_sequence(sequence))
    pm = load_model(model.urdf, model.model_id, model.srdf, model.limits_yaml)
    checker = CollisionChecker(pm)
    lower, upper = pm.limits.lower_rad, pm.limits.upper_rad
    for signs in itertools.product((1.0, -1.0), repeat=len(q0)):
        step = AMPLITUDE_RAD * np.array(signs)
        goals = [np.clip(q0 + step, lower, upper), np.clip(q0 - step, lower, upper)]
        if all(checker.is_valid(goal) for goal in goals):
            return goals
    raise RuntimeError(f"{sequence}: no two free goals {AMPLITUDE_RAD} rad about {q0.tolist()}")


def back_and_forth(
    fleet: UpProcess, robot: str, model_id: str, sequence: str, end_s: float, tally: Tally
) -> None:
    """Plan and execute between two goals about the power-up pose until ``end_s``."""
    goals = two_goals(sequence, _position(fleet, robot))
    i = 0
    while time.monotonic() < end_s:
        goal = goals[i % 2]
        i += 1
        plan = PlanRequest.from_dict(
            {"goal": {"joints": goal.tolist()}, "model_id": model_id, "execute": True}
        )
        tally.sent += 1
        with MotionWatch(fleet.session, robot) as watch:
            t0 = time.perf_counter()
            try:
                reply = request(
                    fleet.session, keys.planner_plan(robot), Trajectory, plan, timeout_s=30
                )
            except ReplyError as exc:
                tally.problems.append(f"plan {i}: {exc.kind}: {exc}"[:200])
                if exc.kind == "timeout":
                    continue
                tally.answered += 1
                continue
            tally.round_trip_ms.append(1e3 * (time.perf_counter() - t0))
            tally.answered += 1
            if not (reply.stats or {}).get("executed"):
                tally.problems.append(f"plan {i}: not executed: {(reply.stats or {}).get('bus')}")
                continue
            tally.executed += 1
            try:
                end = watch.wait(reply.points[-1].t, 30.0)
            except MoirsError as exc:
                tally.problems.append(f"motion {i}: {exc}"[:200])
                continue
            if end.outcome == "done":
                tally.done += 1
            else:
                tally.problems.append(f"motion {i}: {end.outcome}: {end.reason}"[:200])


def processes(fleet: UpProcess) -> dict[str, int]:
    """Every process of the fleet by ``robot/command`` (the router: ``moirs up``)."""
    procs = {"router (moirs up)": fleet.process.pid}
    for pid in children_of(fleet.process.pid):
        try:
            argv = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
            robot = argv[argv.index(b"--robot") + 1].decode()
        except (OSError, ValueError, IndexError):
            robot = "?"
        procs[f"{robot}/{name_of(pid)}"] = pid
    return procs


def bus_timing(fleet: UpProcess, robot: str) -> dict[str, Any]:
    data = get_bytes(fleet.session, keys.service_status(robot, "actuator_bus"), timeout_s=5.0)
    return dict(json.loads(data or b"{}").get("details", {}))


def run_fleet(n: int, args: argparse.Namespace) -> bool:
    cells = [(f"{ROBOT}{i}", args.sequence) for i in range(1, n + 1)]
    with tempfile.TemporaryDirectory(prefix="bench-fleet-") as tmp:
        t0 = time.monotonic()
        with UpProcess(Path(tmp), cells=cells) as fleet:
            try:
                ids = {robot: fleet.wait_ready(timeout_s=600, robot=robot) for robot, _ in cells}
            except TimeoutError as exc:
                # an overloaded machine: say which cell did not come up and what its logs say
                print(f"\n{n} cells of {args.sequence}: not every cell came up: {exc}")
                _print_log_tails(Path(tmp), cells)
                print("  holds: NO")
                return False
            ready_s = time.monotonic() - t0
            procs = processes(fleet)
            rss0 = {name: rss_mb(pid) for name, pid in procs.items()}
            cpu0 = {name: cpu_seconds(pid) for name, pid in procs.items()}
            w0 = time.perf_counter()
            end_s = time.monotonic() + args.seconds
            tallies = {robot: Tally() for robot, _ in cells}
            threads = [
                threading.Thread(
                    target=back_and_forth,
                    args=(fleet, robot, ids[robot], args.sequence, end_s, tallies[robot]),
                    daemon=True,
                )
                for robot, _ in cells
            ]
            for thread in threads:
                thread.start()
            # RSS after a fifth of the run: the first motions allocate once (caches, JIT, the
            # bus's buffers), and flat means no growth after that
            time.sleep(args.seconds / 5)
            rss_warm = {name: rss_mb(pid) for name, pid in procs.items()}
            for thread in threads:
                thread.join(args.seconds + 120)
            elapsed = time.perf_counter() - w0
            load = os.getloadavg()
            cpu = {name: (cpu_seconds(pid) - cpu0[name]) / elapsed for name, pid in procs.items()}
            rss1 = {name: rss_mb(pid) for name, pid in procs.items()}
            timing = {robot: bus_timing(fleet, robot) for robot, _ in cells}
    return report(n, args, ready_s, tallies, timing, cpu, (rss0, rss_warm, rss1), load)


def _print_log_tails(log_dir: Path, cells: list[tuple[str, str]]) -> None:
    """The last lines of discovery's and the bus's log of each cell that is not ready."""
    for robot, _ in cells:
        for name in ("discovery", "actuator-bus"):
            path = log_dir / robot / f"{name}.log"
            lines = path.read_text(errors="replace").splitlines()[-3:] if path.exists() else []
            for line in lines:
                print(f"  {robot}/{name}: {line[:160]}")


def report(
    n: int,
    args: argparse.Namespace,
    ready_s: float,
    tallies: dict[str, Tally],
    timing: dict[str, dict[str, Any]],
    cpu: dict[str, float],
    rss: tuple[dict[str, float], dict[str, float], dict[str, float]],
    load: tuple[float, float, float],
) -> bool:
    print(f"\n{n} cells of {args.sequence}, {args.seconds:g} s of motions each")
    print(f"  every cell ready {ready_s:.1f} s after the start")
    sent = sum(t.sent for t in tallies.values())
    answered = sum(t.answered for t in tallies.values())
    done = sum(t.done for t in tallies.values())
    executed = sum(t.executed for t in tallies.values())
    trips = np.array([ms for t in tallies.values() for ms in t.round_trip_ms] or [np.nan])
    print(
        f"  plans sent {sent}, answered {answered}, executed {executed}, motions done {done}; "
        f"round trip median {np.median(trips):.1f} ms, p95 {np.percentile(trips, 95):.1f} ms"
    )
    missed = 0
    for robot, t in sorted(timing.items()):
        missed += int(t.get("missed_cycles", 0))
        print(
            f"  {robot}: bus {t.get('cycles', '?')} cycles, missed {t.get('missed_cycles', '?')}, "
            f"lateness p50 {t.get('lateness_p50_us', '?')} µs, p99 {t.get('lateness_p99_us', '?')} µs; "
            f"{tallies[robot].done} motions"
        )
        for problem in tallies[robot].problems[:3]:
            print(f"    {problem}")
    kinds: dict[str, list[str]] = defaultdict(list)
    for name in cpu:
        kinds[name.split("/")[-1]].append(name)
    print(f"  CPU, % of one core (load average {load[0]:.1f} {load[1]:.1f} {load[2]:.1f}):")
    for kind, names in sorted(kinds.items(), key=lambda kv: -sum(cpu[n] for n in kv[1])):
        total = sum(cpu[name] for name in names)
        print(
            f"    {kind:20s} {total:7.1%}  ({len(names)} process(es), {total / len(names):.1%} each)"
        )
    print(f"    {'total':20s} {sum(cpu.values()):7.1%}  ({sum(cpu.values()) / n:.1%} a cell)")
    rss0, rss_warm, rss1 = rss
    growth = {name: rss1[name] - rss_warm[name] for name in rss_warm if rss1.get(name)}
    worst = max(growth.items(), key=lambda kv: kv[1]) if growth else ("-", 0.0)
    print(
        f"  RSS: {sum(rss0.values()):.0f} MB at the start of the motions, "
        f"{sum(rss_warm.values()):.0f} MB a fifth into them, {sum(rss1.values()):.0f} MB at "
        f"their end; most grown since the fifth: {worst[0]} {worst[1]:+.1f} MB"
    )
    holds = missed == 0 and answered == sent and done == sent and worst[1] <= RSS_FLAT_MB
    print(f"  holds (0 missed, every plan answered and done, RSS flat): {'yes' if holds else 'NO'}")
    return holds


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cells", type=int, nargs="+", default=[2, 4, 8])
    parser.add_argument("--seconds", type=float, default=300.0)
    parser.add_argument("--sequence", default=DEFAULT_SEQUENCE)
    parser.add_argument("--spinners", type=int, default=0, help="busy loops beside the fleet")
    args = parser.parse_args()
    spin = "import time\nend = time.monotonic() + 7200\nwhile time.monotonic() < end: pass"
    spinners = [subprocess.Popen([sys.executable, "-c", spin]) for _ in range(args.spinners)]
    held = []
    try:
        for n in args.cells:
            if run_fleet(n, args):
                held.append(n)
    finally:
        for proc in spinners:
            proc.kill()
    print(f"\nlargest N that held: {max(held) if held else 'none'} (of {args.cells})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
