"""CPU per process of one simulated cell (issue 22): idle and moving, 100 and 250 Hz.

Starts ``moirs up`` (the embedded router, the simulator, discovery, modelgen, the planner; no
recorder) on a port of its own, and the actuator bus as its own process at ``--hz``; waits for
the drives to be ready; then reads each process's CPU time from ``/proc/PID/stat`` over
``--seconds`` with the arm holding still (*idle*) and while it moves back and forth (*moving*:
a 0.3 rad sine on every joint, started at the measured pose). ``--no-sim`` runs the same
services without the simulator (an empty chain: what the services cost waiting for drives).
The bus's timing (cycles missed, lateness p50/p99 since bring-up) is read from ``bus/status``
when the bus publishes it there.

Goals (issue 22): bus + discovery <= 10 % of a core for the idle 6-DoF arm at 100 Hz, <= 15 %
while it moves; the whole simulated cell <= 40 %.

Run: ``python bench/bench_cpu.py [--hz 100 250] [--seconds 20] [--idle-seconds S] [--spinners N]
[--port 21100] [--no-sim] [--profile DIR]`` (``--spinners``: busy loops beside the cell, e.g. 1 for
issue 22's "the other core busy"; ``--hz 250 --seconds 585 --idle-seconds 5 --spinners 1`` is
its 10-minute 250 Hz run: the bus caps a trajectory at 600 s) (``--profile``: py-spy ``record --format raw`` of the bus, discovery, the
simulator and the router during the moving phase, and the top lines of each) (``--threads``:
the idle phase's CPU and wake-ups per thread, ``bench/thread_cpu.py``).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from bench import thread_cpu  # noqa: E402
from common.fabric import keys  # noqa: E402
from common.fabric.messages import Trajectory, TrajectoryPoint  # noqa: E402
from common.fabric.service import put  # noqa: E402
from common.fabric.zenoh_conf import make_config  # noqa: E402

SEQUENCE = "H1-H4(pivot=90)-H4(port=90)-L1-L4(port=90)-L2"
ROBOT = "cpu"
GOAL_BUS_DISCOVERY_IDLE = 0.10
GOAL_BUS_DISCOVERY_MOVING = 0.15
GOAL_CELL = 0.40
_TICK = os.sysconf("SC_CLK_TCK")


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of a process so far (Linux /proc), 0 once it is gone."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return 0.0
    return (int(fields[11]) + int(fields[12])) / _TICK


def rss_mb(pid: int) -> float:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return 0.0


def children_of(pid: int) -> list[int]:
    out: list[int] = []
    with contextlib.suppress(OSError):
        for task in Path(f"/proc/{pid}/task").iterdir():
            text = (task / "children").read_text().split()
            out += [int(c) for c in text]
    return out


def name_of(pid: int) -> str:
    try:
        argv = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
    except OSError:
        return "?"
    words = [a.decode() for a in argv if a]
    if "-m" in words and words[words.index("-m") + 1].startswith("services."):
        return words[words.index("-m") + 1].rsplit(".", 1)[-1]  # a service's child process
    if "-m" in words and len(words) > words.index("-m") + 2:
        return words[words.index("-m") + 2]
    return Path(words[0]).name if words else "?"


def back_and_forth(model_id: str, q0: np.ndarray, seconds: float, rate_hz: float) -> Trajectory:
    """0.2 rad out and back on every joint from ``q0``, every 4 s: ``q0 + A sin⁴(w t)``, which
    starts at rest with no acceleration (the bus refuses a trajectory that does not)."""
    w = 2 * np.pi / 8.0
    amp = 0.2
    points = []
    seconds = 4.0 * np.ceil(seconds / 4.0)  # end at rest: sin(w t) = 0 every 4 s
    for t in np.arange(0.0, seconds + 1e-9, 1.0 / min(rate_hz, 50.0)):
        s, c = np.sin(w * t), np.cos(w * t)
        points.append(
            TrajectoryPoint(
                float(t),
                tuple(float(x) for x in q0 + amp * s**4),
                tuple([float(4 * amp * w * s**3 * c)] * len(q0)),
                tuple([float(4 * amp * w * w * s * s * (3 * c * c - s * s))] * len(q0)),
            )
        )
    names = tuple(f"joint_{i + 1}" for i in range(len(q0)))
    return Trajectory(model_id, names, tuple(points))


class Cell:
    """``moirs up`` (without the bus) plus the actuator bus at ``hz``, on ``port``."""

    def __init__(self, port: int, hz: float, sim: bool, log_dir: Path) -> None:
        self.endpoint = f"tcp/127.0.0.1:{port}"
        env = dict(os.environ, PYTHONPATH=str(REPO))
        env.pop("ZENOH_CONFIG", None)
        py = sys.executable
        only = "sim,discovery,modelgen,planner" if sim else "discovery,modelgen,planner"
        self.up = subprocess.Popen(
            [py, "-m", "moirs", "up", "--listen", self.endpoint, "--robot", ROBOT,
             "--sequence", SEQUENCE, "--no-record", "--only", only, "--log-dir", str(log_dir)],
            env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        )  # fmt: skip
        self.session = self._connect()
        self.bus = subprocess.Popen(
            [py, "-m", "moirs", "actuator-bus", "--robot", ROBOT, "--connect", self.endpoint,
             "--cycle-hz", f"{hz:g}", "--log-level", "warning",
             "--state-file", str(log_dir / "bus.executing")],
            env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        )  # fmt: skip
        self.states: list[dict[str, Any]] = []
        self.session.declare_subscriber(keys.bus_joint_states(ROBOT), self._on_state)

    def _connect(self) -> zenoh.Session:
        deadline = time.monotonic() + 30
        while True:
            try:
                return zenoh.open(make_config(mode="client", connect=[self.endpoint]))
            except zenoh.ZError:
                if time.monotonic() > deadline or self.up.poll() is not None:
                    raise
                time.sleep(0.2)

    def _on_state(self, sample: zenoh.Sample) -> None:
        if len(self.states) > 100:
            del self.states[:50]
        self.states.append(json.loads(sample.payload.to_bytes()))

    def processes(self) -> dict[str, int]:
        procs = {"router (moirs up)": self.up.pid, "actuator-bus": self.bus.pid}
        for pid in children_of(self.up.pid):
            # a warm spare (moirs.standby) waits on its stdin pipe: its memory is a cost, its
            # CPU none; named apart so that it never stands in for the service it replaces
            spare = os.readlink(f"/proc/{pid}/fd/0").startswith("pipe:")
            procs[f"{name_of(pid)} (spare)" if spare else name_of(pid)] = pid
        # the bus's own children (its trajectory gateway, a decoder) are the bus's cost too
        for pid in children_of(self.bus.pid):
            procs[f"actuator-bus: {name_of(pid)}"] = pid
        return procs

    def status(self, key: str | None = None) -> dict[str, Any]:
        for reply in self.session.get(key or keys.bus_status(ROBOT), timeout=2.0):
            if reply.ok is not None:
                return dict(json.loads(reply.ok.payload.to_bytes()))
        return {}

    def timing(self) -> dict[str, Any]:
        """The bus's state and its cycle timing since bring-up (its service status)."""
        bus = self.status()
        service = self.status(keys.service_status(ROBOT, "actuator_bus"))
        return {"state": bus.get("state"), "reason": str(bus.get("reason", ""))[:80]} | dict(
            service.get("details", {})
        )

    def wait_ready(self, timeout_s: float) -> dict[str, Any]:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            status = self.status()
            reason = str(status.get("reason", ""))
            joints = len(SEQUENCE.split("-"))
            # discovery may name part of the chain first: wait for the whole arm
            if reason.startswith(f"ready: {joints} drives") and self.states:
                return status
            time.sleep(0.5)
        raise RuntimeError(f"the drives did not come up in {timeout_s:g} s: {self.status()}")

    def move(self, seconds: float, hz: float) -> None:
        status = self.status()
        q0 = np.array(self.states[-1]["position"])
        trajectory = back_and_forth(status["model_id"], q0, seconds, hz)
        put(self.session, keys.bus_trajectory(ROBOT), trajectory)
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline:  # a refused motion would measure a holding arm
            status = self.status()
            if status.get("state") == "executing":
                return
            if str(status.get("reason", "")).startswith("refused"):
                raise RuntimeError(f"the bus refused the motion: {status['reason']}")
            time.sleep(0.05)
        raise RuntimeError(f"the motion did not start in 10 s: {status}")

    def close(self) -> None:
        self.session.close()
        for proc in (self.bus, self.up):
            if proc.poll() is None:
                proc.send_signal(signal.SIGINT)
        for proc in (self.bus, self.up):
            try:
                proc.wait(20)
            except subprocess.TimeoutExpired:
                proc.kill()


def measure(procs: dict[str, int], seconds: float) -> tuple[dict[str, float], float]:
    """Share of one core per process over ``seconds``, and the machine's load average."""
    before = {name: cpu_seconds(pid) for name, pid in procs.items()}
    t0 = time.perf_counter()
    time.sleep(seconds)
    elapsed = time.perf_counter() - t0
    shares = {name: (cpu_seconds(pid) - before[name]) / elapsed for name, pid in procs.items()}
    return shares, os.getloadavg()[0]


@contextlib.contextmanager
def profiling(procs: dict[str, int], out: Path | None, seconds: float) -> Iterator[None]:
    """py-spy ``record --format raw`` of the interesting processes while the block runs."""
    spy = shutil.which("py-spy") or str(Path(sys.executable).with_name("py-spy"))
    running = []
    if out is not None and Path(spy).exists():
        out.mkdir(parents=True, exist_ok=True)
        for name in ("actuator-bus", "discovery", "sim", "router (moirs up)"):
            if name in procs:
                path = out / f"{name.split()[0]}.txt"
                # --gil: samples of the thread holding the GIL, i.e. Python at work (Zenoh's
                # Rust threads and sleeps do not show)
                cmd = [spy, "record", "--format", "raw", "--rate", "100", "--nonblocking", "--gil",
                       "--duration", str(int(seconds)), "--pid", str(procs[name]), "-o", str(path)]  # fmt: skip
                running.append(
                    (
                        path,
                        subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL),
                    )
                )
    yield
    for path, proc in running:
        try:
            proc.wait(seconds + 30)
        except subprocess.TimeoutExpired:
            proc.kill()
        time.sleep(1.0)  # py-spy writes the file as it exits
        if path.exists():
            print(f"\n  profile {path.name} (py-spy --gil: Python holding the GIL):")
            for line in top_frames(path, 8):
                print(f"    {line}")


def _function(frame: str) -> str:
    """``name (file:line)`` without the line: samples add up per function."""
    name, _, where = frame.partition(" (")
    return f"{name} ({where.rsplit(':', 1)[0]})" if where else name


def top_frames(raw: Path, n: int) -> list[str]:
    """The functions with the most samples in a py-spy raw (collapsed stacks) file: self time,
    then inclusive time (threading and module frames left out)."""
    own: dict[str, int] = {}
    inclusive: dict[str, int] = {}
    total = 0
    for line in raw.read_text().splitlines():
        stack, _, count = line.rpartition(" ")
        if not count.isdigit():
            continue
        frames = [_function(f) for f in stack.split(";")]
        own[frames[-1]] = own.get(frames[-1], 0) + int(count)
        for frame in set(frames):
            inclusive[frame] = inclusive.get(frame, 0) + int(count)
        total += int(count)
    rank = lambda d: sorted(d.items(), key=lambda kv: -kv[1])  # noqa: E731
    lines = [f"{total} samples; self:"]
    lines += [f"  {c / max(total, 1):5.1%}  {f}" for f, c in rank(own)[:n]]
    lines.append("inclusive:")
    lines += [
        f"  {c / max(total, 1):5.1%}  {f}"
        for f, c in rank(inclusive)
        if "threading.py" not in f and "<module>" not in f
    ][:n]
    return lines


def bus_and_discovery(shares: dict[str, float]) -> float:
    """The bus (with its child processes) and discovery: the goal's pair."""
    bus = sum(v for k, v in shares.items() if k.startswith("actuator-bus"))
    return bus + shares.get("discovery", 0.0)


def report(title: str, shares: dict[str, float], load: float, timing: dict[str, Any]) -> None:
    print(f"\n{title} (load average {load:.1f})")
    for name, share in sorted(shares.items(), key=lambda kv: -kv[1]):
        print(f"  {name:20s} {share:6.1%}")
    cell = sum(shares.values())
    no_sim = cell - shares.get("sim", 0.0)
    bd = bus_and_discovery(shares)
    print(f"  {'total':20s} {cell:6.1%}   (without the simulator {no_sim:.1%})")
    print(f"  bus + discovery      {bd:6.1%}")
    if timing:
        print(f"  bus timing: {json.dumps(timing)}")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--hz", type=float, nargs="+", default=[100.0, 250.0])
    parser.add_argument("--seconds", type=float, default=20.0)
    parser.add_argument("--port", type=int, default=21100)
    parser.add_argument("--no-sim", action="store_true", help="also run without the simulator")
    parser.add_argument("--only-no-sim", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--profile", type=Path, default=None, metavar="DIR")
    parser.add_argument("--settle", type=float, default=5.0, help="s after ready before measuring")
    parser.add_argument(
        "--idle-seconds", type=float, default=None, help="the idle phase (default: --seconds)"
    )
    parser.add_argument(
        "--spinners", type=int, default=0, help="busy-loop processes beside the cell (load)"
    )
    parser.add_argument("--threads", action="store_true", help="idle CPU per thread too")
    args = parser.parse_args()
    idle_s = args.seconds if args.idle_seconds is None else args.idle_seconds
    spin = "import time\nend = time.monotonic() + 7200\nwhile time.monotonic() < end: pass"
    spinners = [subprocess.Popen([sys.executable, "-c", spin]) for _ in range(args.spinners)]
    try:
        return _run(args, idle_s)
    finally:
        for proc in spinners:
            proc.kill()


def _run(args: argparse.Namespace, idle_s: float) -> int:
    results: list[tuple[str, float, bool]] = []
    for i, hz in enumerate(args.hz):
        for sim in [False] if args.only_no_sim else [True, False] if args.no_sim else [True]:
            with tempfile.TemporaryDirectory(prefix="bench-cpu-") as tmp:
                cell = Cell(args.port + i * 2 + (0 if sim else 1), hz, sim, Path(tmp))
                try:
                    what = "" if sim else ", no simulator"
                    if sim:
                        cell.wait_ready(90)
                    time.sleep(args.settle)
                    procs = cell.processes()
                    before = {n: thread_cpu.snapshot(p) for n, p in procs.items()}
                    shares, load = measure(procs, idle_s)
                    after = {n: thread_cpu.snapshot(p) for n, p in procs.items()}
                    timing = cell.timing()
                    report(f"{SEQUENCE} idle at {hz:g} Hz{what}", shares, load, timing)
                    if args.threads:
                        thread_cpu.print_threads(procs, before, after, idle_s)
                    bd = bus_and_discovery(shares)
                    results.append((f"idle {hz:g} Hz{what}", bd, sim))
                    if sim:
                        cell.move(args.seconds + 5, hz)
                        time.sleep(1.0)
                        profile = args.profile / f"{hz:g}hz" if args.profile else None
                        with profiling(procs, profile, args.seconds):
                            shares, load = measure(procs, args.seconds)
                        timing = cell.timing()
                        report(f"{SEQUENCE} moving at {hz:g} Hz", shares, load, timing)
                        bd = bus_and_discovery(shares)
                        results.append((f"moving {hz:g} Hz", bd, sim))
                        results.append((f"cell moving {hz:g} Hz", sum(shares.values()), sim))
                        rss = {n: round(rss_mb(p)) for n, p in procs.items()}
                        print(f"  RSS MB: {rss}")
                finally:
                    cell.close()
    print("\ngoals (issue 22):")
    for what, value, _sim in results:
        if what == "idle 100 Hz":
            goal = GOAL_BUS_DISCOVERY_IDLE
        elif what == "moving 100 Hz":
            goal = GOAL_BUS_DISCOVERY_MOVING
        elif what.startswith("cell"):
            goal = GOAL_CELL
        else:
            continue
        verdict = "met" if value <= goal else "NOT met"
        print(f"  {what}: {value:.1%} (goal <= {goal:.0%}): {verdict}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
