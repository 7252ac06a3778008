"""Discovery of a 6-module chain: power-up to published sequence, incl. the final empty probe.

Prints wall times (median and worst of RUNS) for a hot start (discovery already running when
the chain powers up) and a cold start (discovery starts next to a powered, unaddressed chain),
on the in-process ``virtual`` bus, and the frames used per module with the time they need on a
real 1 Mbit/s bus (worst-case bit stuffing).

Then (issue 21 item 3) ``--power-ups N`` (default 200) random valid arms of 2-6 modules under
load (``--spinners``, default 4 spinning processes): discovery as a process, the arm in a
simulator process with the twin's dynamics, on the ``zenoh`` CAN interface
(``tests/discovery_rig.py``). Prints the wrong sequences published (goal 0), the arms never
completed, and the time from power-up to the first sequence and from it to the full arm
(goal within 2 s). ``--power-ups 0`` skips it.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import threading
import time
from pathlib import Path

import can

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from common.canbus.busload import BITRATE, frame_bits
from common.model.sequence import parse_sequence
from services.discovery.service import Discovery
from simulator import SimChain

SEQUENCE = "H1-H2(pivot=90)-H4(pivot=-45,port=330)-L3(port=30)-L4(pivot=45)-L2"
RUNS = 20


class Tap(can.Listener):
    """Counts every frame on the channel, with its wire length."""

    def __init__(self) -> None:
        self.frames: list[tuple[float, int]] = []

    def on_message_received(self, msg: can.Message) -> None:
        # Heartbeats are the modules' own traffic, not discovery's; boot-ups (state 0) count.
        if 0x700 < msg.arbitration_id < 0x780 and bytes(msg.data) != b"\0":
            return
        self.frames.append((time.perf_counter(), len(msg.data)))


def run_once(index: int, hot: bool) -> tuple[float, list[tuple[float, int]]]:
    channel = f"bench-discovery-{index}-{hot}"
    tap_bus = can.Bus(interface="virtual", channel=channel)
    tap = Tap()
    notifier = can.Notifier(tap_bus, [tap], timeout=0.05)
    done = threading.Event()
    chain = SimChain(can.Bus(interface="virtual", channel=channel), SEQUENCE)
    discovery = Discovery(can.Bus(interface="virtual", channel=channel))
    discovery.listeners.append(lambda m: done.set() if m and m.sequence == SEQUENCE else None)
    if hot:
        discovery.start()
        time.sleep(0.3)  # discovery idles, probing an empty bus
        t0 = time.perf_counter()
        chain.start()
    else:
        chain.start()
        t0 = time.perf_counter()
        discovery.start()
    done.wait(5)
    elapsed = time.perf_counter() - t0
    assert discovery.latest is not None and discovery.latest.sequence == SEQUENCE
    frames = [(t, n) for t, n in tap.frames if t0 <= t <= t0 + elapsed]
    discovery.close()
    chain.close()
    notifier.stop()
    tap_bus.shutdown()
    return elapsed, frames


def power_ups(count: int, spinners: int, seed: int, port: int) -> None:
    from tests.discovery_rig import PowerUpRig, Spinners, random_arms, summarize

    print(f"{count} power-ups of random arms (2-6 modules), seed {seed}, {spinners} spinners")
    start = time.monotonic()
    with Spinners(spinners), PowerUpRig(port=port) as rig:
        results = []
        for index, arm in enumerate(random_arms(seed, count)):
            result = rig.power_up(arm)
            results.append(result)
            if result.wrong or result.full_s is None:
                print(
                    f"  power-up {index}: {result.arm}: wrong {result.wrong}, "
                    f"full {'never' if result.full_s is None else 'yes'}",
                    flush=True,
                )
    summary = summarize(results)
    firsts = sorted(r.first_s for r in results if r.first_s is not None)
    afters = sorted(r.full_after_first_s for r in results if r.full_after_first_s is not None)
    print(f"  wrong sequences published: {len(summary['wrong'])}")  # type: ignore[arg-type]
    print(f"  never full: {len(summary['never_full'])}")  # type: ignore[arg-type]
    print(f"  full > 2 s after the first sequence: {len(summary['full_over_2s_after_first'])}")  # type: ignore[arg-type]
    print(f"  first sequence partial: {summary['partial_first']}")
    if firsts:
        print(
            f"  power-up to first sequence: median {statistics.median(firsts):.3f} s, "
            f"p95 {firsts[int(0.95 * (len(firsts) - 1))]:.3f} s, max {firsts[-1]:.3f} s"
        )
    if afters:
        print(f"  first sequence to full arm: max {afters[-1]:.3f} s")
    print(f"  wall {time.monotonic() - start:.0f} s")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--power-ups", type=int, default=200)
    parser.add_argument("--spinners", type=int, default=4)
    parser.add_argument("--seed", type=int, default=21)
    parser.add_argument("--port", type=int, default=22010, help="the router's port")
    args = parser.parse_args()
    modules = parse_sequence(SEQUENCE).dof
    print(f"discovery of {SEQUENCE} ({modules} modules), {RUNS} runs, virtual bus")
    for hot in (True, False):
        results = [run_once(i, hot) for i in range(RUNS)]
        walls = [r[0] * 1e3 for r in results]
        frames = results[len(results) // 2][1]
        bits = sum(frame_bits(n) for _, n in frames)
        label = (
            "hot (chain powers up under running discovery)" if hot else "cold (discovery starts)"
        )
        print(f"  {label}: median {statistics.median(walls):.1f} ms, worst {max(walls):.1f} ms")
        print(
            f"    frames {len(frames)} ({len(frames) / modules:.1f} per module), "
            f"{bits / BITRATE * 1e3:.2f} ms on a 1 Mbit/s bus "
            f"({bits / BITRATE * 1e3 / modules:.2f} ms per module)"
        )
    if args.power_ups:
        power_ups(args.power_ups, args.spinners, args.seed, args.port)


if __name__ == "__main__":
    main()
