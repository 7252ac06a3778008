"""System benchmark (issue 5): plug to model, and the Zenoh round trip between processes.

* Plug to model: ``moirs up`` (simulator, discovery, modelgen) runs as a subprocess; a
  client puts ``sim/plug`` and times until it holds the new URDF (the put on
  ``model/urdf`` whose robot has one more joint). Then ``sim/unplug`` takes it away again,
  so every round is the same plug.
* Round trip: a query from this process to a queryable in another process, through the
  embedded router, 2,000 times.

Run: ``python bench/bench_system.py [--rounds N]``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import zenoh

from common.fabric import keys
from moirs.harness import UpProcess, wait_info

ECHO = """
import sys, time, zenoh
from common.fabric.zenoh_conf import make_config
with zenoh.open(make_config(mode="client", connect=[sys.argv[1]])) as s:
    q = s.declare_queryable("bench/echo", lambda query: query.reply("bench/echo", b"pong"))
    print("ready", flush=True)
    sys.stdin.read()
"""


def percentile(values: list[float], p: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, round(p / 100 * (len(ordered) - 1)))]


def plug_to_model(session: zenoh.Session, rounds: int) -> list[float]:
    got = threading.Event()
    want_joints = [0]
    seq_at: list[float] = []

    def on_sequence(sample: zenoh.Sample) -> None:
        if sample.kind != zenoh.SampleKind.PUT:
            return
        if len(json.loads(sample.payload.to_bytes())["modules"]) == want_joints[0]:
            seq_at.append(time.perf_counter())

    session.declare_subscriber(keys.discovery_sequence(), on_sequence)

    def on_urdf(sample: zenoh.Sample) -> None:
        if f'name="joint_{want_joints[0]}"'.encode() in sample.payload.to_bytes():
            got.set()

    session.declare_subscriber(keys.model_urdf(), on_urdf)
    times, to_sequence = [], []
    for i in range(rounds):
        want_joints[0] = 4
        got.clear()
        # A new twist every round: a new model id, so modelgen's cache never answers.
        unit = f"L3(pivot={-45 + 15 * (i % 10)},port={30 * (i // 10 % 12)})"
        t0 = time.perf_counter()
        session.put(keys.sim_plug(), json.dumps({"unit": unit}))
        if not got.wait(5):
            raise SystemExit("plug: no new URDF within 5 s")
        times.append(time.perf_counter() - t0)
        if seq_at:
            to_sequence.append(seq_at[-1] - t0)
        seq_at.clear()
        # Back to 3 joints, and wait for that model so the next plug starts clean.
        session.put(keys.sim_unplug(), json.dumps({"position": 4}))
        wait_info(session, lambda info: info["dof"] == 3, timeout_s=5)
    print(
        f"  of which plug to published sequence (discovery): p50 "
        f"{percentile(to_sequence, 50) * 1e3:.0f} ms, p95 {percentile(to_sequence, 95) * 1e3:.0f} ms"
    )
    return times


def round_trip(session: zenoh.Session, endpoint: str, n: int) -> list[float]:
    child = subprocess.Popen(
        [sys.executable, "-c", ECHO, endpoint],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    assert child.stdout is not None and child.stdin is not None
    child.stdout.readline()
    # The queryable's declaration takes a moment to reach the router.
    deadline = time.monotonic() + 10
    while not any(r.ok is not None for r in session.get("bench/echo", timeout=1)):
        if time.monotonic() > deadline:
            raise SystemExit("echo queryable never answered")
    times = []
    try:
        for _ in range(n):
            t0 = time.perf_counter()
            replies = list(session.get("bench/echo", timeout=2))
            times.append(time.perf_counter() - t0)
            assert replies and replies[0].ok is not None
    finally:
        child.stdin.close()
        child.wait(10)
    return times[100:]  # warm-up


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--rounds", type=int, default=40)
    args = parser.parse_args()
    with (
        tempfile.TemporaryDirectory() as tmp,
        UpProcess(Path(tmp), only=("sim", "discovery", "modelgen")) as up,
    ):
        up.wait_info(lambda info: info["dof"] == 3)
        times = plug_to_model(up.session, args.rounds)
        print(
            f"plug to model ({args.rounds} plugs of a new L3 on H1-L3(pivot=90,port=45)-L1, uncached): "
            f"p50 {percentile(times, 50) * 1e3:.0f} ms, p95 {percentile(times, 95) * 1e3:.0f} ms, "
            f"max {max(times) * 1e3:.0f} ms (goal p95 <= 300 ms)"
        )
        rtt = round_trip(up.session, up.endpoint, 2000)
        print(
            f"Zenoh query round trip between two processes via the router: "
            f"p50 {statistics.median(rtt) * 1e6:.0f} us, p99 {percentile(rtt, 99) * 1e6:.0f} us"
        )


if __name__ == "__main__":
    main()
