"""Recorder throughput: the MCAP writer alone, and the whole Zenoh path.

1. writer: ``McapLog.write`` of 200-byte messages into a file, no Zenoh.
2. end to end: a publisher process puts 200-byte messages as fast as it can (congestion
   control BLOCK) through an in-process router to the recorder, which writes MCAP; the file
   is then read back and every sequence number checked, so "nothing lost" is measured.

Goal (issue 5): >= 50k messages/s of 200 B, nothing lost. Run ``python bench/bench_recorder.py``.

3. kills (issue 21 item 5, ``--kills K``, default 3; 0 skips): a router with the supervisor's
   :class:`~services.recorder.cache.RecentCache` (as ``moirs up`` runs them), a counter put at
   250 Hz, ``moirs record`` as a process SIGKILLed K times (``--spinners`` busy processes,
   default 2) and restarted 0.3 s later on the same ``-o``. Prints the counters missing around
   each kill across all parts, in seconds (goal <= 0.5 s per kill).
"""

from __future__ import annotations

import argparse
import itertools
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import zenoh  # noqa: E402
from mcap.reader import make_reader  # noqa: E402

from common.fabric import keys  # noqa: E402
from common.fabric.zenoh_conf import make_config, start_router  # noqa: E402
from services.recorder.mcap_log import McapLog  # noqa: E402
from services.recorder.record import Recorder, RecorderOptions  # noqa: E402

SIZE_B = 200
MOIRS = (sys.executable, "-m", "moirs")
KEY = keys.bus_joint_states()


def payload(i: int) -> bytes:
    head = b"%010d" % i
    return head + b"x" * (SIZE_B - len(head))


def bench_writer(n: int, directory: str) -> float:
    path = os.path.join(directory, "writer.mcap")
    data = [payload(i) for i in range(1000)]
    with McapLog(path) as log:
        channel = log.register_channel(KEY, "application/octet-stream")
        start = time.perf_counter()
        for i in range(n):
            now = time.time_ns()
            log.write(channel, data[i % 1000], now, now)
        elapsed = time.perf_counter() - start
    return n / elapsed


def publish(endpoint: str, n: int) -> None:
    with zenoh.open(make_config(connect=[endpoint])) as session:
        pub = session.declare_publisher(KEY, congestion_control=zenoh.CongestionControl.BLOCK)
        while not pub.matching_status.matching:
            time.sleep(0.01)
        data = [payload(i) for i in range(n)]
        start = time.perf_counter()
        for d in data:
            pub.put(d)
        elapsed = time.perf_counter() - start
        print(f"{n / elapsed:.0f}", flush=True)
        time.sleep(0.5)  # let the last batches leave before the session closes


def bench_end_to_end(n: int, directory: str) -> tuple[float, float, int]:
    path = os.path.join(directory, "e2e.mcap")
    with start_router() as router, zenoh.open(router.client_config()) as session:
        recorder = Recorder(session, RecorderOptions(output=path, key_expr=keys.robot_all()))
        with recorder:
            proc = subprocess.Popen(
                [sys.executable, __file__, "--publish", router.endpoint, str(n)],
                stdout=subprocess.PIPE,
                text=True,
            )
            first: float | None = None
            deadline = time.monotonic() + 120
            while recorder.message_count < n and time.monotonic() < deadline:
                if first is None and recorder.message_count:
                    first = time.perf_counter()
                time.sleep(0.001)
            last = time.perf_counter()
            out, _ = proc.communicate(timeout=30)
    with open(path, "rb") as f:
        seen = [int(m.data[:10]) for _s, _c, m in make_reader(f).iter_messages()]
    lost = n - len(set(seen))
    rate = n / (last - (first or last)) if first else 0.0
    return rate, float(out.strip() or 0), lost


def bench_kills(kills: int, spinners: int, directory: str, port: int) -> list[float]:
    """Seconds of the counter lost around each SIGKILL of the recorder."""
    import signal
    import threading

    from services.recorder.cache import RecentCache
    from services.recorder.files import run_files
    from services.recorder.replay import iter_recording

    key, rate_hz = "moirs/arm/test/counter", 250
    output = Path(directory) / "killed.mcap"
    spin = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(spinners)]
    sent: list[float] = []
    kill_at: list[int] = []
    stop = threading.Event()
    env = dict(os.environ, PYTHONPATH=str(REPO))
    try:
        with start_router(port) as router, RecentCache(router.session, "arm"):
            session = zenoh.open(router.client_config())
            ups: list[bool] = []
            watch = session.liveliness().declare_subscriber(
                keys.alive("arm", "recorder"), lambda s: ups.append(s.kind == zenoh.SampleKind.PUT)
            )
            pub = session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)

            def recorder() -> subprocess.Popen[bytes]:
                return subprocess.Popen(
                    [
                        *MOIRS,
                        "record",
                        "-o",
                        str(output),
                        "--connect",
                        router.endpoint,
                        "--no-foxglove",
                    ],
                    env=env,
                    stdout=subprocess.DEVNULL,
                    stderr=subprocess.DEVNULL,
                )

            def wait_up(count: int) -> None:
                deadline = time.monotonic() + 60
                while sum(ups) < count and time.monotonic() < deadline:
                    time.sleep(0.01)

            def publish() -> None:
                while not stop.is_set():
                    sent.append(time.monotonic())
                    pub.put(str(len(sent) - 1).encode())
                    time.sleep(1 / rate_hz)

            proc = recorder()
            wait_up(1)
            thread = threading.Thread(target=publish, daemon=True)
            thread.start()
            for k in range(kills):
                time.sleep(2.0)
                proc.send_signal(signal.SIGKILL)
                proc.wait(timeout=10)
                kill_at.append(len(sent))
                time.sleep(0.3)
                proc = recorder()
                wait_up(k + 2)
            time.sleep(2.0)
            stop.set()
            thread.join(5)
            proc.terminate()
            proc.wait(timeout=60)
            watch.undeclare()
            session.close()
    finally:
        stop.set()
        for p in spin:
            p.kill()
            p.wait()
    got = {
        int(m.data) for part in run_files(output) for c, m in iter_recording(part) if c.topic == key
    }
    bounds = [0, *[(a + b) // 2 for a, b in itertools.pairwise(kill_at)], len(sent)]
    return [
        sum(1 for i in range(lo, hi) if i not in got) / rate_hz
        for lo, hi in itertools.pairwise(bounds)
    ]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("-n", type=int, default=300_000, help="messages per run")
    parser.add_argument("--publish", nargs=2, metavar=("ENDPOINT", "N"), help=argparse.SUPPRESS)
    parser.add_argument("--kills", type=int, default=3, help="recorder SIGKILLs (0: skip)")
    parser.add_argument("--spinners", type=int, default=2, help="busy processes during kills")
    parser.add_argument("--port", type=int, default=22020, help="the kill run's router port")
    args = parser.parse_args()
    if args.publish:
        publish(args.publish[0], int(args.publish[1]))
        return 0
    with tempfile.TemporaryDirectory() as directory:
        writer_rate = bench_writer(args.n, directory)
        print(f"writer only:  {writer_rate:,.0f} messages/s of {SIZE_B} B")
        rate, publish_rate, lost = bench_end_to_end(args.n, directory)
        print(
            f"end to end:   {rate:,.0f} messages/s of {SIZE_B} B recorded, {lost} lost of "
            f"{args.n:,} (publisher put {publish_rate:,.0f}/s)"
        )
        losses = bench_kills(args.kills, args.spinners, directory, args.port) if args.kills else []
    ok = writer_rate >= 50_000 and rate >= 50_000 and lost == 0
    print("goal >= 50k messages/s, nothing lost:", "met" if ok else "NOT met")
    if args.kills:
        print(
            f"kills: {args.kills} SIGKILLs with {args.spinners} spinners, lost per kill (s): "
            + ", ".join(f"{x:.3f}" for x in losses)
            + f"; goal <= 0.5 s: {'met' if max(losses) <= 0.5 else 'NOT met'}"
        )
        ok = ok and max(losses) <= 0.5
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
