"""The dedicated timing loop: one call per cycle on a monotonic deadline schedule.

Cycle ``k`` is due at ``t0 + k * period`` (``time.perf_counter_ns``). The thread sleeps until
a little before the deadline, then spins to it, then calls ``on_cycle(k)``. How little is
learnt: ``time.sleep`` overshoots by the kernel's timer slack (the thread asks for 1 µs instead
of Linux's 50 µs) plus scheduling, so the spin is 1.5 times the recent overshoot, between
:data:`SPIN_MIN_NS` and :data:`SPIN_NS` (a fixed 300 µs spin was 3 % of a core at 100 Hz,
7.5 % at 250 Hz). A cycle whose deadline is already a whole period in the past when the
thread gets to it is *missed*: it is skipped, counted, and the schedule moves on (it never
bunches up cycles to catch up, which would burst frames on the bus). Lateness (call time minus
deadline) of every cycle goes into a ring buffer for the jitter figures, and into a histogram
(10 µs bins) for the percentiles since a mark (:meth:`CycleStats.timing`), however long ago.

The thread asks Linux for real-time scheduling (SCHED_FIFO, :data:`RT_PRIORITY`), as a
controller's loop does (ros2_control's too): with both cores busy, a normal thread waits its
turn behind every runnable process and misses cycles. ``$MOIRS_RT_PRIORITY`` sets the priority
(0: normal scheduling). Without the right (CAP_SYS_NICE) it runs as a normal thread and says
so once. The thread sleeps between cycles, so it cannot hog a core; Linux's RT throttling caps
it at 95 % anyway.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import logging
import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = ["RT_PRIORITY", "SPIN_MIN_NS", "SPIN_NS", "CycleLoop", "CycleMark", "CycleStats"]

log = logging.getLogger("moirs.actuator_bus.streamer")

#: at most this long a spin before a deadline (sleep overshoot on Linux is ~50-100 µs) ...
SPIN_NS = 300_000
#: ... and at least this long
SPIN_MIN_NS = 30_000
_RING = 1 << 16
_BIN_NS = 10_000
_BINS = 10_000  # 10 µs bins up to 100 ms; the last one holds anything later
_PR_SET_TIMERSLACK = 29
#: SCHED_FIFO priority of the timing thread (1..99; ``$MOIRS_RT_PRIORITY``, 0 = none)
RT_PRIORITY = 20
RT_PRIORITY_ENV = "MOIRS_RT_PRIORITY"


def _realtime(priority: int) -> bool:
    """SCHED_FIFO at ``priority`` for the calling thread; False where not allowed."""
    if priority <= 0 or not hasattr(os, "sched_setscheduler"):
        return False
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (OSError, ValueError) as exc:
        log.info("timing loop: no real-time scheduling (%s); running as a normal thread", exc)
        return False
    return True


def _fine_timer_slack() -> None:
    """Ask Linux for 1 µs of timer slack on this thread (the default 50 µs is sleep overshoot)."""
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or None, use_errno=True)
        libc.prctl(_PR_SET_TIMERSLACK, 1000, 0, 0, 0)
    except (OSError, AttributeError):  # not Linux: the spin covers the overshoot
        pass


@dataclass(frozen=True, slots=True)
class CycleMark:
    """The counters of a :class:`CycleStats` at one moment (e.g. when the drives came up)."""

    cycles: int
    missed: int
    histogram: np.ndarray
    at_ns: int


class CycleStats:
    """Per cycle (last 65,536): lateness of the call and of its return (ns, vs the deadline);
    cycles run, cycles missed."""

    def __init__(self) -> None:
        self.lateness_ns = np.zeros(_RING, dtype=np.int64)
        self.finish_ns = np.zeros(_RING, dtype=np.int64)
        self.histogram = np.zeros(_BINS, dtype=np.int64)  # lateness, 10 µs bins
        self.cycles = 0
        self.missed = 0
        self.busy_ns = 0  # time spent inside on_cycle

    def reset(self) -> None:
        self.cycles = self.missed = self.busy_ns = 0
        self.histogram[:] = 0

    def mark(self) -> CycleMark:
        """Now, to measure from (see :meth:`timing`)."""
        return CycleMark(self.cycles, self.missed, self.histogram.copy(), time.time_ns())

    def timing(self, since: CycleMark | None = None) -> dict[str, Any]:
        """Cycles run and missed, lateness p50/p99/max of the cycles run (µs, the upper edge
        of a 10 µs bin) since ``since`` (default: since the loop started or was reset)."""
        hist = self.histogram if since is None else self.histogram - since.histogram
        cycles = self.cycles - (since.cycles if since else 0)
        out: dict[str, Any] = {
            "cycles": int(cycles),
            "missed_cycles": int(self.missed - (since.missed if since else 0)),
        }
        if since is not None:
            out["since_ns"] = since.at_ns
        total = int(hist.sum())
        if total:
            cum = np.cumsum(hist)
            # a bin's upper edge: the figure never flatters the loop
            p50, p99 = ((np.searchsorted(cum, q * total) + 1) * _BIN_NS / 1e3 for q in (0.5, 0.99))
            out.update(
                lateness_p50_us=float(p50),
                lateness_p99_us=float(p99),
                lateness_max_us=float((np.flatnonzero(hist)[-1] + 1) * _BIN_NS / 1e3),
            )
        return out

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
        #: the thread runs with real-time scheduling (known once it started)
        self.realtime = False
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
        _fine_timer_slack()
        try:
            priority = int(os.environ.get(RT_PRIORITY_ENV, RT_PRIORITY))
        except ValueError:
            log.warning("$%s is not an integer; using %d", RT_PRIORITY_ENV, RT_PRIORITY)
            priority = RT_PRIORITY
        self.realtime = _realtime(priority)
        period = self.period_ns
        stats = self.stats
        histogram = stats.histogram
        k = 0
        deadline = time.perf_counter_ns() + period
        clock = time.perf_counter_ns
        spin = SPIN_NS
        while not self._stop.is_set():
            remaining = deadline - clock()
            if remaining > spin:
                wake = deadline - spin
                time.sleep((remaining - spin) / 1e9)
                over = clock() - wake
                # 1.5 x the overshoot now, or the recent spin slowly decaying
                spin = min(SPIN_NS, max(SPIN_MIN_NS, over + over // 2, spin - spin // 64))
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
            histogram[min(late // _BIN_NS, _BINS - 1)] += 1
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
