"""The dedicated timing loop: one call per cycle on a monotonic deadline schedule.

Cycle ``k`` is due at ``t0 + k * period`` (``time.perf_counter_ns``). The thread sleeps until
:data:`SPIN_NS` before the deadline (``time.sleep`` overshoots by ~50-100 µs on Linux), then
spins to it, then calls ``on_cycle(k)``. A cycle whose deadline is already a whole period in
the past when the thread gets to it is *missed*: it is skipped, counted, and the schedule moves
on (it never bunches up cycles to catch up, which would burst frames on the bus). Lateness
(call time minus deadline) of every cycle goes into a ring buffer for the jitter figures.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable

import numpy as np

__all__ = ["SPIN_NS", "CycleLoop", "CycleStats"]

log = logging.getLogger("moirs.actuator_bus.streamer")

#: wake this long before a deadline and spin the rest (sleep overshoot on Linux is ~50-100 µs)
SPIN_NS = 300_000
_RING = 1 << 16


class CycleStats:
    """Per cycle (last 65,536): lateness of the call and of its return (ns, vs the deadline);
    cycles run, cycles missed."""

    def __init__(self) -> None:
        self.lateness_ns = np.zeros(_RING, dtype=np.int64)
        self.finish_ns = np.zeros(_RING, dtype=np.int64)
        self.cycles = 0
        self.missed = 0
        self.busy_ns = 0  # time spent inside on_cycle

    def reset(self) -> None:
        self.cycles = self.missed = self.busy_ns = 0

    def lateness_us(self) -> np.ndarray:
        n = min(self.cycles, _RING)
        return self.lateness_ns[:n] / 1e3

    def finish_us(self) -> np.ndarray:
        """When each cycle's work (SYNC, watchdogs, setpoints, RPDOs) was done."""
        n = min(self.cycles, _RING)
        return self.finish_ns[:n] / 1e3


class CycleLoop:
    """Calls ``on_cycle(k)`` every ``period_s`` on its own thread until :meth:`stop`."""

    def __init__(
        self, period_s: float, on_cycle: Callable[[int], None], *, name: str = "bus-cycle"
    ) -> None:
        if not period_s > 0:
            raise ValueError(f"cycle period must be > 0 s, got {period_s!r}")
        self.period_ns = round(period_s * 1e9)
        self.on_cycle = on_cycle
        self.stats = CycleStats()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True, name=name)

    def start(self) -> CycleLoop:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive() and self._thread is not threading.current_thread():
            self._thread.join(timeout=2.0)

    def _run(self) -> None:
        period = self.period_ns
        stats = self.stats
        k = 0
        deadline = time.perf_counter_ns() + period
        clock = time.perf_counter_ns
        while not self._stop.is_set():
            remaining = deadline - clock()
            if remaining > SPIN_NS:
                time.sleep((remaining - SPIN_NS) / 1e9)
            while clock() < deadline:
                pass
            now = clock()
            late = now - deadline
            if late >= period:  # we slept through whole cycles: skip them, do not burst
                skipped = late // period
                stats.missed += skipped
                k += skipped
                deadline += skipped * period
                late -= skipped * period
            slot = stats.cycles % _RING
            stats.lateness_ns[slot] = late
            try:
                self.on_cycle(k)
            except Exception:  # the loop must outlive a bad cycle
                log.exception("cycle %d failed", k)
            done = clock()
            stats.finish_ns[slot] = done - deadline
            stats.cycles += 1
            stats.busy_ns += done - now
            k += 1
            deadline += period
