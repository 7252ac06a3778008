"""ROS 2 bridge and rosbag2 export benchmark (issue 15).

1. Bus joint state -> zenoh-ros2-sdk subscriber, at ``--hz`` (100) for ``--seconds`` (60), 6
   joints. This process hosts the Zenoh router and puts ``bus/joint_states`` (``stamp_ns`` =
   the put time) and the 6-DoF arm's URDF; the bridge runs as ``moirs ros2`` in its own process
   (it also computes ``/tf`` for every state); a zenoh-ros2-sdk ``ROS2Subscriber`` in a third
   process decodes ``/joint_states`` and takes ``receive time - header.stamp``. Lost = states
   put whose stamp never arrived. Bridge CPU = its user + system time over the window.
2. Export: a recording of ``--export-states`` joint states (written with the recorder's own
   McapLog) to a rosbag2 with ``export_rosbag2``; messages/s counted both as recorded samples
   read and as ROS 2 messages written (/joint_states + /tf).

Run: ``python bench/bench_ros2.py [--seconds 60] [--hz 100] [--export-states 100000]``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from common.fabric import keys  # noqa: E402
from common.fabric.messages import JointState  # noqa: E402
from common.fabric.service import put  # noqa: E402
from common.fabric.zenoh_conf import start_router  # noqa: E402
from common.model.sequence import parse_sequence  # noqa: E402
from common.model.urdf import sequence_to_urdf  # noqa: E402

ROBOT = "bench"
SEQUENCE = "H1-H3(pivot=90)-H3-L3-L3-L1"
JOINTS = tuple(f"joint_{i}" for i in range(1, 7))


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of a process so far (Linux /proc)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def client(endpoint: str) -> None:
    """Child process: an sdk subscriber; prints {stamp_ns: latency_ms} as JSON at EOF of stdin."""
    from zenoh_ros2_sdk import ROS2Subscriber
    from zenoh_ros2_sdk.session import ZenohSession

    from services.ros2_bridge import interfaces

    interfaces.zenoh_ros2_sdk_registry()  # the shipped .msg files
    host, port = endpoint.removeprefix("tcp/").rsplit(":", 1)
    session = ZenohSession.get_instance(host, int(port))
    latencies: dict[int, float] = {}

    def on_state(msg: object) -> None:
        now = time.time_ns()
        stamp = msg.header.stamp  # type: ignore[attr-defined]
        stamp_ns = stamp.sec * 1_000_000_000 + stamp.nanosec
        latencies[stamp_ns] = (now - stamp_ns) / 1e6

    sub = ROS2Subscriber("/joint_states", interfaces.JOINT_STATE, on_state)
    # Baseline in the same process: the moirs key itself, one Zenoh hop, no bridge.
    direct: dict[int, float] = {}

    def on_bus(sample: Any) -> None:
        now = time.time_ns()
        stamp_ns = json.loads(sample.payload.to_bytes())["stamp_ns"]
        direct[stamp_ns] = (now - stamp_ns) / 1e6

    raw = session.session.declare_subscriber(keys.bus_joint_states(ROBOT), on_bus)
    print("ready", flush=True)
    sys.stdin.readline()
    sub.close()
    raw.undeclare()
    print(json.dumps({"bridge": latencies, "direct": direct}), flush=True)
    session.close()


def bench_bridge(seconds: float, hz: float) -> dict[str, Any]:
    import zenoh

    env = dict(os.environ, PYTHONPATH=str(REPO))
    with start_router() as router, zenoh.open(router.client_config()) as session:
        endpoint = router.endpoint
        bridge = subprocess.Popen(
            [sys.executable, "-m", "moirs", "ros2", "--robot", ROBOT, "--connect", endpoint],
            env=env,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        sdk = subprocess.Popen(
            [sys.executable, __file__, "--client", endpoint],
            env=env,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
        )
        try:
            assert sdk.stdout is not None and sdk.stdin is not None
            assert sdk.stdout.readline().strip() == "ready"
            urdf = sequence_to_urdf(parse_sequence(SEQUENCE))
            put(session, keys.model_urdf(ROBOT), (urdf, "application/xml"))
            time.sleep(3.0)  # the bridge is up, has the URDF, the sdk subscription is routed
            publisher = session.declare_publisher(
                keys.bus_joint_states(ROBOT),
                encoding=zenoh.Encoding("application/json"),
                congestion_control=zenoh.CongestionControl.BLOCK,
            )
            period = 1.0 / hz
            sent: list[int] = []
            cpu0, wall0 = cpu_seconds(bridge.pid), time.monotonic()
            next_t = wall0
            t = 0.0
            while time.monotonic() - wall0 < seconds:
                q = 0.3 * np.sin(2 * np.pi * 0.2 * t + np.arange(6))
                stamp = time.time_ns()
                state = JointState(stamp, JOINTS, tuple(q.tolist()), tuple((0.0 * q).tolist()), ())
                publisher.put(state.to_json())
                sent.append(stamp)
                t += period
                next_t += period
                time.sleep(max(0.0, next_t - time.monotonic()))
            cpu1, wall1 = cpu_seconds(bridge.pid), time.monotonic()
            time.sleep(3.0)  # the last ones arrive, even on a loaded machine
            sdk.stdin.write("stop\n")
            sdk.stdin.flush()
            result = json.loads(sdk.stdout.readline())
            latencies = {int(k): v for k, v in result["bridge"].items()}
            direct = np.array(list(result["direct"].values()))
        finally:
            for proc in (sdk, bridge):
                proc.terminate()
                proc.wait(10)
    got = np.array([latencies[s] for s in sent if s in latencies])
    lost_at = [i for i, s in enumerate(sent) if s not in latencies]
    return {
        "sent": len(sent),
        "lost": len(lost_at),
        "lost_at": lost_at[:10],
        "rate_hz": len(sent) / (wall1 - wall0),
        "p50_ms": float(np.percentile(got, 50)),
        "p99_ms": float(np.percentile(got, 99)),
        "max_ms": float(got.max()),
        "direct_p50_ms": float(np.percentile(direct, 50)),
        "direct_p99_ms": float(np.percentile(direct, 99)),
        "bridge_cpu_pct": 100.0 * (cpu1 - cpu0) / (wall1 - wall0),
    }


def bench_export(states: int) -> dict[str, float]:
    from services.recorder.mcap_log import McapLog
    from services.ros2_bridge.export import export_rosbag2

    with tempfile.TemporaryDirectory() as tmp:
        rec = Path(tmp) / "rec.mcap"
        mcap = McapLog(str(rec))
        urdf_channel = mcap.register_channel(keys.model_urdf(), "application/xml")
        state_channel = mcap.register_channel(keys.bus_joint_states(), "application/json")
        t0 = 1_700_000_000_000_000_000
        mcap.write(urdf_channel, sequence_to_urdf(parse_sequence(SEQUENCE)).encode(), t0, t0)
        rng = np.random.default_rng(0)
        for i in range(states):
            stamp = t0 + (i + 1) * 10_000_000
            q = tuple(rng.uniform(-2, 2, 6).tolist())
            mcap.write(state_channel, JointState(stamp, JOINTS, q, q, ()).to_json(), stamp, stamp)
        mcap.close()
        start, cpu_start = time.perf_counter(), time.process_time()
        stats = export_rosbag2(rec, Path(tmp) / "bag")
        elapsed, cpu = time.perf_counter() - start, time.process_time() - cpu_start
    return {
        "recorded_samples": states + 1,
        "written": stats.total,
        "seconds": elapsed,
        "samples_per_s": (states + 1) / elapsed,
        "written_per_s": stats.total / elapsed,
        "cpu_seconds": cpu,
        "written_per_cpu_s": stats.total / cpu,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seconds", type=float, default=60.0)
    parser.add_argument("--hz", type=float, default=100.0)
    parser.add_argument("--export-states", type=int, default=100_000)
    parser.add_argument("--client", metavar="ENDPOINT", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.client:
        client(args.client)
        return
    print(f"uptime: {os.popen('uptime').read().strip()}")
    bridge = bench_bridge(args.seconds, args.hz)
    print(
        f"bus joint state -> zenoh-ros2-sdk subscriber, {bridge['rate_hz']:.1f} Hz x {args.seconds:g} s, 6 joints: "
        f"p50 {bridge['p50_ms']:.3f} ms, p99 {bridge['p99_ms']:.3f} ms, max {bridge['max_ms']:.3f} ms"
    )
    print(
        f"baseline, bus joint state -> plain Zenoh subscriber in the same process (no bridge): "
        f"p50 {bridge['direct_p50_ms']:.3f} ms, p99 {bridge['direct_p99_ms']:.3f} ms"
    )
    print(f"lost: {bridge['lost']} of {bridge['sent']} (first indices {bridge['lost_at']})")
    print(f"bridge CPU: {bridge['bridge_cpu_pct']:.1f} % of a core")
    export = bench_export(args.export_states)
    print(
        f"export to rosbag2: {export['recorded_samples']} recorded samples in {export['seconds']:.2f} s = "
        f"{export['samples_per_s']:.0f} samples/s read, {export['written_per_s']:.0f} ROS 2 messages/s written "
        f"({export['written']} messages: /joint_states + /tf + URDF topics); "
        f"CPU {export['cpu_seconds']:.2f} s = {export['written_per_cpu_s']:.0f} messages per CPU second"
    )
    print(f"uptime: {os.popen('uptime').read().strip()}")


if __name__ == "__main__":
    main()
