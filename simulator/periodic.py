"""The simulated modules' periodic frames (their heartbeats): one clock per period, one send
per chain and tick.

A real module's heartbeat is its own frame on its own timer. Six modules with a thread and a
Zenoh sample each made 60 samples a second on a 100 ms heartbeat, and every receiver (the
actuator bus, discovery, the recorder) woke two threads for each: on this 2-core VM a thread
wake-up costs about 0.1 ms of CPU, more than the frame's Python. Here the tasks of one period
share a thread, and a tick hands each chain its modules' frames at once
(:meth:`simulator.chain.SimChain.transmit_all`): one sample of 6 NMT frames, unless faults
are injected, which then apply frame by frame as before. A task's first frame comes at the
clock's next tick, within one period of its start (CiA 301 asks only that the heartbeat
come every period).
"""

from __future__ import annotations

import threading
import time
from collections import defaultdict
from typing import TYPE_CHECKING, ClassVar

import can

if TYPE_CHECKING:
    from simulator.chain import SimChain
    from simulator.module import SimModule

__all__ = ["PeriodicFrame"]


class PeriodicFrame:
    """A frame that ``module`` sends every ``period_s`` (what canopen's ``send_periodic``
    returns: :meth:`update` its data, :meth:`stop` it)."""

    def __init__(self, module: SimModule, msg: can.Message, period_s: float) -> None:
        if not period_s > 0:
            raise ValueError(f"period {period_s!r} s: expected > 0")
        self.module = module
        self.msg = msg
        self.period_s = float(period_s)
        _Clock.add(self)

    def update(self, data: bytes | list[int]) -> None:
        self.msg = can.Message(
            arbitration_id=self.msg.arbitration_id, data=bytes(data), is_extended_id=False
        )

    def stop(self) -> None:
        _Clock.remove(self)


class _Clock:
    """One thread per period, ticking on a fixed grid (no drift), while it has tasks."""

    _registry: ClassVar[dict[float, _Clock]] = {}
    _lock: ClassVar[threading.Lock] = threading.Lock()

    def __init__(self, period_s: float) -> None:
        self.period_s = period_s
        self.tasks: set[PeriodicFrame] = set()
        self._thread = threading.Thread(target=self._run, daemon=True, name="sim-periodic")

    @classmethod
    def add(cls, task: PeriodicFrame) -> None:
        with cls._lock:
            clock = cls._registry.get(task.period_s)
            if clock is None:
                clock = cls._registry[task.period_s] = cls(task.period_s)
                clock._thread.start()
            clock.tasks.add(task)

    @classmethod
    def remove(cls, task: PeriodicFrame) -> None:
        with cls._lock:
            clock = cls._registry.get(task.period_s)
            if clock is not None:
                clock.tasks.discard(task)

    def _run(self) -> None:
        period_ns = round(self.period_s * 1e9)
        due = time.monotonic_ns() + period_ns
        while True:
            time.sleep(max(0, due - time.monotonic_ns()) / 1e9)
            now = time.monotonic_ns()
            due += period_ns
            if due <= now:  # slept through ticks (a stalled process): go on, no burst
                due = now + period_ns
            with self._lock:
                if not self.tasks:  # the last one stopped: the next add starts a new clock
                    del self._registry[self.period_s]
                    return
                tasks = list(self.tasks)
            by_chain: dict[SimChain, list[tuple[SimModule, can.Message]]] = defaultdict(list)
            for task in tasks:
                chain = task.module.chain
                if chain is not None and not task.module.muted:  # as SimModule.transmit
                    by_chain[chain].append((task.module, task.msg))
            for chain, frames in by_chain.items():
                chain.transmit_all(frames)
