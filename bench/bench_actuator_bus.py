"""Actuator-bus benchmark (issue 7): 500 Hz CSP cycles to 6 simulated joints.

The actuator bus runs in this process (so its timing-loop statistics can be read) next to an
embedded Zenoh router. The simulated chain with its dynamics (``moirs sim``) and discovery
(``moirs discovery``) run as their own processes on the ``zenoh`` CAN bus, as under
``moirs up``; a joint-state client runs as a third process and measures the latency from each
cycle's last TPDO (the joint state's ``stamp_ns``, taken when the frame arrived) to its own
receipt. The arm follows a 0.3 rad sine on every joint for the whole run.

Run: ``python bench/bench_actuator_bus.py [--seconds 60] [--hz 500] [--can zenoh|virtual]``.
With ``--can virtual`` the chain runs in this process on python-can's virtual bus instead
(no Zenoh for CAN, but one GIL for the drives and the master).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import can
import numpy as np
import zenoh

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from common.canbus.busload import cycle_load  # noqa: E402
from common.fabric import keys  # noqa: E402
from common.fabric.messages import Status, Trajectory, TrajectoryPoint  # noqa: E402
from common.fabric.service import Service, put  # noqa: E402
from common.fabric.zenoh_conf import make_config, start_router  # noqa: E402
from services.actuator_bus.executor import BusOptions  # noqa: E402
from services.actuator_bus.service import BusService  # noqa: E402

ROBOT = "bench"
SEQUENCE = "H1-H3(pivot=90)-H3-L3-L3-L1"


def client(endpoint: str, seconds: float) -> None:
    """Child process: joint-state latencies (ms) for ``seconds``, as one JSON line."""
    latencies: list[float] = []
    with zenoh.open(make_config(mode="client", connect=[endpoint])) as session:

        def on_state(sample: zenoh.Sample) -> None:
            now = time.time_ns()
            latencies.append((now - json.loads(sample.payload.to_bytes())["stamp_ns"]) / 1e6)

        sub = session.declare_subscriber(keys.bus_joint_states(ROBOT), on_state)
        print("ready", flush=True)
        sys.stdin.readline()  # the parent says go
        latencies.clear()
        time.sleep(seconds)
        sub.undeclare()
    print(json.dumps(latencies), flush=True)


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of a process so far (Linux /proc)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def sine_trajectory(model_id: str, n: int, seconds: float) -> Trajectory:
    w = 2 * np.pi / 4.0  # 4 s period: 0.47 rad/s peak, inside every velocity limit
    amp = 0.3
    points = []
    for t in np.arange(0.0, seconds, 0.02):
        # ramps in with sin^2 so that it starts at rest
        s = np.sin(w * t)
        points.append(
            TrajectoryPoint(
                float(t),
                tuple([amp * s * s] * n),
                tuple([amp * 2 * s * np.cos(w * t) * w] * n),
                tuple([amp * 2 * w * w * np.cos(2 * w * t)] * n),
            )
        )
    return Trajectory(model_id, tuple(f"joint_{i + 1}" for i in range(n)), tuple(points))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=60.0)
    parser.add_argument("--hz", type=float, default=500.0)
    parser.add_argument("--can", choices=["zenoh", "virtual"], default="zenoh")
    parser.add_argument("--client", metavar="ENDPOINT", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.client:
        client(args.client, args.seconds)
        return 0

    env = dict(os.environ, PYTHONPATH=str(REPO))
    env.pop("ZENOH_CONFIG", None)
    py = sys.executable
    procs: list[subprocess.Popen[str]] = []
    local: list[object] = []
    with start_router() as router:
        ep = router.endpoint
        common = ["--robot", ROBOT, "--connect", ep, "--log-level", "warning"]
        session = zenoh.open(router.client_config())
        if args.can == "zenoh":
            for cmd in (["sim", "--sequence", SEQUENCE], ["discovery"]):
                procs.append(
                    subprocess.Popen([py, "-m", "moirs", *cmd, *common], env=env, text=True)
                )
            can_bus = can.Bus(interface="zenoh", channel=keys.can(ROBOT), zenoh_session=session)
        else:
            from services.discovery.service import Discovery
            from simulator.chain import SimChain
            from simulator.twin import ArmTwin

            twin = ArmTwin()
            chain = SimChain(
                can.Bus(interface="virtual", channel="bench"),
                SEQUENCE,
                drive_factory=twin.drive_factory,
            )
            twin.bind(chain)
            chain.start()
            twin.start()
            local += [twin, chain]
            can_bus = can.Bus(interface="virtual", channel="bench")
        watcher = subprocess.Popen(
            [py, __file__, "--client", ep, "--seconds", str(args.seconds)],
            env=env,
            text=True,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
        )
        statuses: list[Status] = []
        session.declare_subscriber(
            keys.bus_status(ROBOT),
            lambda s: statuses.append(Status.from_json(s.payload.to_bytes())),
        )
        with Service(session, ROBOT, "actuator_bus", handle_signals=False) as svc:
            bus_service = BusService(svc, can_bus=can_bus, options=BusOptions(cycle_hz=args.hz))
            bus_service.start()
            if args.can == "virtual":  # discovery in this process hands over the chain directly
                discovery = Discovery(can.Bus(interface="virtual", channel="bench"))
                discovery.listeners.append(
                    lambda message: message and bus_service._on_sequence(message, None)
                )
                local.insert(0, discovery.start())
            deadline = time.monotonic() + 30
            while time.monotonic() < deadline:
                if statuses and statuses[-1].reason.startswith("ready"):
                    break
                time.sleep(0.1)
            else:
                print("the drives did not come up:", statuses[-1:] or "no status")
                return 1
            model_id, bus = statuses[-1].model_id, bus_service.bus
            assert watcher.stdout is not None and watcher.stdin is not None
            watcher.stdout.readline()
            put(session, keys.bus_trajectory(ROBOT), sine_trajectory(model_id, 6, args.seconds + 5))
            time.sleep(0.5)
            stats = bus.loop.stats
            stats.reset()
            statuses_before = len(statuses)
            watcher.stdin.write("go\n")
            watcher.stdin.flush()
            t0 = time.perf_counter()
            cpu0 = time.process_time()
            children0 = [cpu_seconds(p.pid) for p in procs]
            time.sleep(args.seconds)
            elapsed = time.perf_counter() - t0
            cpu = time.process_time() - cpu0
            children = [cpu_seconds(p.pid) - c for p, c in zip(procs, children0, strict=True)]
            cycles, missed = stats.cycles, stats.missed
            late, finish = stats.lateness_us(), stats.finish_us()
            changes = statuses[statuses_before:]
            state = statuses[-1]
            bus_service.close()
            can_bus.shutdown()  # before the chain stops: nobody left to hold its frames back
        latencies = np.array(json.loads(watcher.stdout.readline()))
        watcher.wait(10)
        for proc in procs:
            proc.terminate()
        for proc in procs:
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                print(f"{proc.args[3]} did not stop on SIGTERM within 10 s; killed")
                proc.kill()
        for obj in local:
            obj.close()  # type: ignore[attr-defined]
        session.close()

    load = cycle_load(round(args.hz), 6)
    expected = args.hz * elapsed
    print(f"actuator bus, {args.hz:g} Hz, 6 joints ({SEQUENCE}), {elapsed:.1f} s, CAN {args.can}")
    print(f"  cycles run {cycles} of {expected:.0f} due; missed {missed}")
    print(
        f"  cycle jitter (wake-up lateness; the SYNC goes out right then) p50 "
        f"{np.percentile(late, 50):.0f} µs, p99 {np.percentile(late, 99):.0f} µs, "
        f"max {late.max():.0f} µs"
    )
    print(
        f"  cycle work done (SYNC, watchdogs, setpoints, 6 RPDOs) p50 "
        f"{np.percentile(finish, 50):.0f} µs, p99 {np.percentile(finish, 99):.0f} µs after the "
        "deadline"
    )
    print(
        f"  joint states at the client: {latencies.size} ({latencies.size / max(cycles, 1):.1%} "
        "of cycles had complete TPDO feedback)"
    )
    if latencies.size:
        print(
            f"  TPDO -> Zenoh client joint state latency p50 {np.percentile(latencies, 50):.2f} "
            f"ms, p99 {np.percentile(latencies, 99):.2f} ms"
        )
    faults = [c for c in changes if c.state == "fault"]
    print(
        f"  status changes during the run: {len(changes)}, faults: {len(faults)}"
        + (f" (first: {faults[0].reason[:120]})" if faults else "")
    )
    print(
        f"  bus load implied: {load.frames_per_cycle} frames/cycle, {load.frames_per_second} "
        f"frames/s, {load.load:.0%} of 1 Mbit/s (worst-case stuffing)"
    )
    shares = ", ".join(
        f"{p.args[3]} {c / elapsed:.0%}" for p, c in zip(procs, children, strict=True)
    )
    print(
        f"  CPU, share of one core: actuator bus (+ router) {cpu / elapsed:.0%}"
        + (f", {shares}" if shares else "")
        + f"; machine load average {os.getloadavg()[0]:.1f}; final status {state.state}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
