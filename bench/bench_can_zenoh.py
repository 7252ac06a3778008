"""The zenoh CAN interface: round trip and throughput, against a 1 Mbit/s bus (~7,400 frames/s).

Two ``ZenohBus`` instances with their own client sessions, through an in-process router on
tcp/127.0.0.1 (multicast scouting off). Round trip: A sends, B echoes, A receives. Throughput:
A sends 8-byte frames back to back, B counts them.
"""

from __future__ import annotations

import statistics
import sys
import threading
import time
from pathlib import Path
from typing import Any

import can

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from common.canbus.busload import frames_per_second
from common.fabric.zenoh_conf import start_router

ROUND_TRIPS = 2000
FRAMES = 50_000


def main() -> None:
    with start_router() as router:
        kwargs: dict[str, Any] = {
            "interface": "zenoh",
            "channel": "moirs/bench/can",
            "zenoh_connect": router.endpoint,
        }
        a, b = can.Bus(**kwargs), can.Bus(**kwargs)
        time.sleep(0.5)
        stop = threading.Event()

        def echo() -> None:
            while not stop.is_set():
                msg = b.recv(0.1)
                if msg is not None and msg.arbitration_id == 0x100:
                    b.send(can.Message(arbitration_id=0x101, data=msg.data, is_extended_id=False))

        thread = threading.Thread(target=echo, daemon=True)
        thread.start()
        rtts: list[int] = []
        for i in range(ROUND_TRIPS):
            t0 = time.perf_counter_ns()
            a.send(
                can.Message(
                    arbitration_id=0x100, data=i.to_bytes(8, "little"), is_extended_id=False
                )
            )
            reply = a.recv(1.0)
            if reply is not None:
                rtts.append(time.perf_counter_ns() - t0)
        stop.set()
        thread.join()
        rtts_us = sorted(r / 1e3 for r in rtts)
        print(
            f"round trip over {len(rtts)} echoes: median {statistics.median(rtts_us):.0f} µs, "
            f"p99 {rtts_us[int(len(rtts_us) * 0.99)]:.0f} µs"
        )

        received = 0
        data = bytes(8)
        start = time.perf_counter()
        for _ in range(FRAMES):
            a.send(can.Message(arbitration_id=0x200, data=data, is_extended_id=False))
        sent_s = time.perf_counter() - start
        while received < FRAMES and b.recv(1.0) is not None:
            received += 1
        total_s = time.perf_counter() - start
        rate = received / total_s
        wire = frames_per_second(8)
        print(
            f"throughput: {received}/{FRAMES} frames in {total_s:.2f} s = {rate:,.0f} frames/s "
            f"(send side {FRAMES / sent_s:,.0f} frames/s); a 1 Mbit/s bus carries {wire:,.0f} "
            f"8-byte frames/s, so {rate / wire:.1f}x"
        )
        a.shutdown()
        b.shutdown()


if __name__ == "__main__":
    main()
