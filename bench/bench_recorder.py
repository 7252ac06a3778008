"""Recorder throughput: the MCAP writer alone, and the whole Zenoh path.

1. writer: ``McapLog.write`` of 200-byte messages into a file, no Zenoh.
2. end to end: a publisher process puts 200-byte messages as fast as it can (congestion
   control BLOCK) through an in-process router to the recorder, which writes MCAP; the file
   is then read back and every sequence number checked, so "nothing lost" is measured.

Goal (issue 5): >= 50k messages/s of 200 B, nothing lost. Run ``python bench/bench_recorder.py``.
"""

from __future__ import annotations

import argparse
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


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("-n", type=int, default=300_000, help="messages per run")
    parser.add_argument("--publish", nargs=2, metavar=("ENDPOINT", "N"), help=argparse.SUPPRESS)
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
    ok = writer_rate >= 50_000 and rate >= 50_000 and lost == 0
    print("goal >= 50k messages/s, nothing lost:", "met" if ok else "NOT met")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
