"""Security and recording benchmarks (issue 14).

* Joint state → client latency, secure against plain, in the same run: two routers in this
  process, one plain TCP and one mTLS with the generated ACL. A publisher process (the
  ``actuator-bus`` certificate on the secure router) puts each ``JointState`` at 200 Hz on
  both, alternately first; a subscriber here (the ``viewer`` certificate) times each against
  the wall-clock stamp in the message.
* Plug → model in secure mode: ``moirs up --secure`` (sim, discovery, modelgen), the
  operator's ``sim/plug``, timed to the new URDF (bench_system.py's method).
* Recorder restarts under ``moirs up``: the recorder is SIGKILLed three times while a client
  puts 1,000 counters/s; per kill, how many of the messages sent while that recorder ran
  are missing from the files, and the time from the first missing one to the kill.

Run: ``python bench/bench_security.py [--seconds S] [--rounds N]``.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import zenoh
from bench_system import percentile, plug_to_model

from common.fabric import keys
from common.fabric.acl import acl_config
from common.fabric.certs import CertDir, client_settings, make_certs, router_settings
from common.fabric.zenoh_conf import apply_settings, start_router
from moirs.harness import UpProcess
from services.recorder.files import run_files
from services.recorder.replay import iter_recording

PUBLISHER = """
import json, sys, time, zenoh
from common.fabric.certs import CertDir, client_settings
from common.fabric.zenoh_conf import apply_settings, make_config
plain_ep, secure_ep, certs, seconds = sys.argv[1], sys.argv[2], CertDir(sys.argv[3]), float(sys.argv[4])
plain = zenoh.open(make_config(connect=[plain_ep]))
secure = zenoh.open(apply_settings(make_config(connect=[secure_ep]), client_settings(certs, "actuator-bus")))
pubs = [s.declare_publisher("moirs/arm/bus/joint_states") for s in (plain, secure)]
print("ready", flush=True); sys.stdin.readline()
end, i = time.monotonic() + seconds, 0
while time.monotonic() < end:
    for pub in (pubs if i % 2 else pubs[::-1]):
        msg = {"stamp_ns": time.time_ns(), "name": ["joint_1", "joint_2", "joint_3"],
               "position": [0.1 * i, 0.2, 0.3], "velocity": [0.0] * 3, "effort": [0.0] * 3}
        pub.put(json.dumps(msg))
    i += 1
    time.sleep(0.005)
plain.close(); secure.close()
"""


def latency(certs: CertDir, seconds: float) -> dict[str, list[float]]:
    plain_router = start_router()
    secure_router = start_router(scheme="tls", settings=router_settings(certs, acl_config()))
    lat: dict[str, list[float]] = {"plain": [], "secure": []}
    sessions = []
    for name, router, settings in (
        ("plain", plain_router, {}),
        ("secure", secure_router, client_settings(certs, "viewer")),
    ):
        session = zenoh.open(apply_settings(router.client_config(), settings))
        sessions.append(session)

        def on(sample: zenoh.Sample, out: list[float] = lat[name]) -> None:
            stamp = json.loads(sample.payload.to_bytes())["stamp_ns"]
            out.append((time.time_ns() - stamp) / 1e9)

        session.declare_subscriber(keys.bus_joint_states(), on)
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1]))
    endpoints = (plain_router.endpoint, secure_router.endpoint)
    child = subprocess.Popen(
        [sys.executable, "-c", PUBLISHER, *endpoints, str(certs.path), str(seconds)],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
        env=env,
    )
    assert child.stdin is not None and child.stdout is not None
    child.stdout.readline()
    time.sleep(1.0)  # both subscriptions reach the publisher's side
    child.stdin.write("go\n")
    child.stdin.flush()
    child.wait(seconds + 30)
    time.sleep(0.5)
    for session in sessions:
        session.close()
    plain_router.close()
    secure_router.close()
    return {k: v[200:] for k, v in lat.items()}  # warm-up


def recorder_kills(tmp: Path, kills: int = 3) -> list[tuple[int, int, float]]:
    """Per kill: (sent while that recorder ran, lost of those, loss window in s)."""
    record = tmp / "run.mcap"
    events: list[tuple[float, bool]] = []
    sent: list[float] = []
    stop = threading.Event()
    with UpProcess(tmp / "logs", only=("sim",), record=record) as up:
        up.session.liveliness().declare_subscriber(
            keys.alive("arm", "recorder"),
            lambda s: events.append((time.monotonic(), s.kind == zenoh.SampleKind.PUT)),
            history=True,
        )

        def publish() -> None:
            pub = up.session.declare_publisher(
                "moirs/arm/bench/counter", congestion_control=zenoh.CongestionControl.BLOCK
            )
            while not stop.is_set():
                sent.append(time.monotonic())
                pub.put(str(len(sent) - 1).encode())
                time.sleep(0.001)

        thread = threading.Thread(target=publish, daemon=True)
        thread.start()
        lives = []
        for kill in range(kills):
            while len(events) < 2 * kill + 1:
                time.sleep(0.01)
            time.sleep(3.0)
            children = Path(f"/proc/{up.process.pid}/task/{up.process.pid}/children")
            pid = next(
                int(c)
                for c in children.read_text().split()
                if b"record" in Path(f"/proc/{c}/cmdline").read_bytes().split(b"\0")
            )
            kill_s = time.monotonic()
            os.kill(pid, signal.SIGKILL)
            lives.append((events[-1][0], kill_s))
            while len(events) < 2 * kill + 2:
                time.sleep(0.01)
        while len(events) < 2 * kills + 1:
            time.sleep(0.01)
        time.sleep(1.0)
        stop.set()
        thread.join(5)
    survived = {
        int(m.data)
        for path in run_files(record)
        for c, m in iter_recording(path)
        if c.topic == "moirs/arm/bench/counter"
    }
    out = []
    for up_s, kill_s in lives:
        during = [i for i, t in enumerate(sent) if up_s + 0.3 <= t <= kill_s]
        lost = [i for i in during if i not in survived]
        window = kill_s - sent[lost[0]] if lost else 0.0
        out.append((len(during), len(lost), window))
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--seconds", type=float, default=20.0)
    parser.add_argument("--rounds", type=int, default=20)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        certs = make_certs(tmp / "certs")
        lat = latency(certs, args.seconds)
        p99 = {k: percentile(v, 99) for k, v in lat.items()}
        for name, values in lat.items():
            print(
                f"joint state -> client, {name}: {len(values)} samples, p50 "
                f"{percentile(values, 50) * 1e3:.2f} ms, p99 {p99[name] * 1e3:.2f} ms"
            )
        print(f"secure / plain p99: {p99['secure'] / p99['plain']:.2f}x (goal <= 1.5x)")

        # plain first, then secure, in the same run: the box is shared, so the pair says
        # what TLS and the ACL cost, the secure figure alone what the goal is measured on
        for name, secure in (("plain", None), ("secure", certs.path)):
            only = ("sim", "discovery", "modelgen")
            with UpProcess(tmp / f"up-{name}", only=only, secure=secure) as up:
                up.wait_info(lambda info: info["dof"] == 3, timeout_s=90)
                times = plug_to_model(up.session, args.rounds)
            print(
                f"plug to model, {name} ({args.rounds} plugs, uncached): p50 "
                f"{percentile(times, 50) * 1e3:.0f} ms, p95 {percentile(times, 95) * 1e3:.0f} ms, "
                f"max {max(times) * 1e3:.0f} ms (goal p95 <= 300 ms secure)"
            )

        for i, (during, lost, window) in enumerate(recorder_kills(tmp), 1):
            print(
                f"recorder kill {i}: {lost} of {during} messages lost (1 kHz), first lost "
                f"{window:.3f} s before the kill (flush window 0.5 s = 500 messages)"
            )


if __name__ == "__main__":
    main()
