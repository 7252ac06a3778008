"""A simulated chain of joint modules on one python-can bus, with the bus-switch rule and faults.

The chain owns the bus (``virtual`` inside one process, ``zenoh`` across processes) and one
receive thread. A frame from the bus reaches module 1, then each next module while every module
before it has a node id: an open switch hides everything downstream, in both directions.
Unplugging a module takes the modules behind it off the bus too, as both power and CAN run
through the chain. Faults (:class:`Faults`) apply to each frame in each direction.
"""

from __future__ import annotations

import contextlib
import functools
import heapq
import itertools
import logging
import random
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

import can

from common.canbus.frames import FrameBatch, messages_of, records_of, send_frames
from common.canbus.objects import COB_RPDO1, COB_SYNC, DEFAULT_HEARTBEAT_MS
from common.fabric.closing import Closing
from common.model.sequence import Sequence, Unit, parse_sequence, parse_unit
from simulator.drive402 import Drive402, ideal_drive, run_cycle
from simulator.module import DriveFactory, SimModule

__all__ = ["DEFAULT_SERIAL_BASE", "Faults", "SimChain"]

log = logging.getLogger("moirs.sim")

DEFAULT_SERIAL_BASE = 0x00100001
#: the cycle's frames, which take the fast path where the bus can tap them (zenoh)
_CYCLE_IDS = (COB_SYNC, *range(COB_RPDO1 + 1, COB_RPDO1 + 0x80))


@dataclass
class Faults:
    """Fault injection: each frame, either way, is dropped with ``drop_rate`` and else delayed."""

    drop_rate: float = 0.0
    delay_s: float = 0.0
    seed: int | None = None

    def __post_init__(self) -> None:
        if not 0.0 <= self.drop_rate < 1.0:
            raise ValueError(f"drop_rate must be in [0, 1), got {self.drop_rate!r}")
        if self.delay_s < 0:
            raise ValueError(f"delay_s must be >= 0, got {self.delay_s!r}")
        self.rng = random.Random(self.seed)

    def drops(self) -> bool:
        return self.drop_rate > 0 and self.rng.random() < self.drop_rate


class _DelayLine:
    """Runs callables ``delay_s`` after they were given, in order, on one thread."""

    def __init__(self) -> None:
        self._heap: list[tuple[int, int, Callable[[], None]]] = []
        self._count = itertools.count()
        self._cv = threading.Condition()
        self._closed = False
        self._thread = threading.Thread(target=self._run, daemon=True, name="sim-delay")
        self._thread.start()

    def call_later(self, delay_s: float, fn: Callable[[], None]) -> None:
        due = time.monotonic_ns() + int(delay_s * 1e9)
        with self._cv:
            heapq.heappush(self._heap, (due, next(self._count), fn))
            self._cv.notify()

    def _run(self) -> None:
        while True:
            with self._cv:
                while not self._closed and (
                    not self._heap or self._heap[0][0] > time.monotonic_ns()
                ):
                    wait = (self._heap[0][0] - time.monotonic_ns()) / 1e9 if self._heap else None
                    self._cv.wait(wait)
                if self._closed:
                    return
                _, _, fn = heapq.heappop(self._heap)
            try:
                fn()
            except Exception:
                log.exception("delayed frame failed")

    def close(self) -> None:
        with self._cv:
            self._closed = True
            self._cv.notify()


class SimChain(Closing):
    """Joint modules in chain order on ``bus``; position 1 is nearest the master."""

    #: seconds the receive thread blocks on the bus before it checks for shutdown
    RECV_TIMEOUT = 0.05

    def __init__(
        self,
        bus: can.BusABC,
        units: Sequence | Iterable[Unit | str] | str = (),
        *,
        faults: Faults | None = None,
        heartbeat_ms: int = DEFAULT_HEARTBEAT_MS,
        drive_factory: DriveFactory | None = ideal_drive,
        serial_base: int = DEFAULT_SERIAL_BASE,
        owns_bus: bool = True,
    ) -> None:
        self.bus = bus
        self.faults = faults or Faults()
        self.heartbeat_ms = heartbeat_ms
        self.drive_factory = drive_factory
        self.frames_in = self.frames_out = self.frames_dropped = 0
        self._owns_bus = owns_bus
        self._serials = itertools.count(serial_base)
        self._lock = threading.RLock()
        self._send_lock = threading.Lock()
        self._modules: list[SimModule] = []
        self._stop = threading.Event()
        self._delay = _DelayLine()
        self._thread: threading.Thread | None = None
        if isinstance(units, str):
            units = parse_sequence(units) if units.strip() else ()
        if isinstance(units, Sequence):
            units = units.units
        for unit in units:
            self._modules.append(self._new_module(unit))

    @classmethod
    def open(
        cls,
        interface: str,
        channel: str,
        units: Sequence | Iterable[Unit | str] | str = (),
        *,
        bus_kwargs: dict[str, Any] | None = None,
        **kwargs: object,
    ) -> SimChain:
        """A chain on a new python-can bus (e.g. ``"virtual"`` or ``"zenoh"``), started."""
        bus = can.Bus(interface=interface, channel=channel, **(bus_kwargs or {}))
        chain = cls(bus, units, **kwargs)  # type: ignore[arg-type]
        return chain.start()

    def _new_module(self, unit: Unit | str) -> SimModule:
        if isinstance(unit, str):
            unit = parse_unit(unit)
        return SimModule(
            unit,
            next(self._serials),
            heartbeat_ms=self.heartbeat_ms,
            drive_factory=self.drive_factory,
        )

    # -- lifetime ---------------------------------------------------------------------------
    def start(self) -> SimChain:
        """Power the chain up and start listening to the bus."""
        with self._lock:
            for module in self._modules:
                module.power_up(self)
        if self._thread is None:
            self._thread = threading.Thread(target=self._receive_loop, daemon=True, name="sim-rx")
            self._thread.start()
        return self

    def power_cycle(self) -> None:
        """All modules lose power and come back unconfigured."""
        with self._lock:
            for module in self._modules:
                module.power_off()
                module.power_up(self)

    def close(self) -> None:
        self._stop.set()
        with self._lock:
            for module in self._modules:
                module.power_off()
        if self._thread is not None:
            self._thread.join(timeout=2 * self.RECV_TIMEOUT + 1)
        self._delay.close()
        if self._owns_bus:
            self.bus.shutdown()

    def __enter__(self) -> SimChain:
        return self.start()

    # -- the chain ----------------------------------------------------------------------------
    @property
    def modules(self) -> tuple[SimModule, ...]:
        with self._lock:
            return tuple(self._modules)

    @property
    def sequence(self) -> Sequence:
        """What is physically plugged, whether or not discovery has seen it."""
        return Sequence(tuple(m.unit for m in self.modules))

    def plug(self, unit: Unit | str, *, serial_number: int | None = None) -> SimModule:
        """Plug a new, unconfigured module at the end of the chain; returns it."""
        module = self._new_module(unit)
        if serial_number is not None:
            module.identity = type(module.identity)(*module.lss.address[:3], serial_number)
            module.lss.identity = module.identity
        with self._lock:
            self._modules.append(module)
            if not self._stop.is_set():
                module.power_up(self)
        log.info("plugged %s at position %d", module.unit, len(self._modules))
        return module

    def unplug(self, position: int) -> list[SimModule]:
        """Unplug the module at ``position`` (1-based); those behind it go with it."""
        with self._lock:
            if (
                isinstance(position, bool)
                or not isinstance(position, int)
                or not (1 <= position <= len(self._modules))
            ):
                raise ValueError(
                    f"unplug position {position!r} is not on the chain (expected 1.."
                    f"{len(self._modules)})"
                )
            removed = self._modules[position - 1 :]
            del self._modules[position - 1 :]
        for module in removed:
            module.power_off()
        log.info("unplugged %d module(s) from position %d", len(removed), position)
        return removed

    def _reachable(self) -> list[SimModule]:
        reachable = []
        with self._lock:
            for module in self._modules:
                reachable.append(module)
                if not module.switch_closed:
                    break
        return reachable

    # -- frames -------------------------------------------------------------------------------
    def _receive_loop(self) -> None:
        # The cycle (SYNC, RPDO1s) comes as one sample on the zenoh interface: recv() below
        # hands it to _on_cycle_frames in one call, in order with the other frames.
        tap = getattr(self.bus, "tap", None)
        cycle_tap = tap(_CYCLE_IDS, self._on_cycle_frames) if tap is not None else None
        try:
            while not self._stop.is_set():
                try:
                    msg = self.bus.recv(self.RECV_TIMEOUT)
                except can.CanError as exc:
                    log.warning("bus receive failed: %s", exc)
                    time.sleep(self.RECV_TIMEOUT)
                    continue
                if msg is None:
                    continue
                self.frames_in += 1
                self._through_faults(self._deliver, msg)
        finally:
            if cycle_tap is not None:
                self.bus.untap(cycle_tap)  # type: ignore[attr-defined]

    def _on_cycle_frames(self, batch: FrameBatch) -> None:
        """A sample of SYNCs and RPDO1s: every drive's part in one call, its TPDOs in one send.
        With faults to inject, or a module whose drive is not a Drive402, frame by frame."""
        if self._stop.is_set():
            return
        modules = [m for m in self._reachable() if not m.muted and m.node is not None]
        if (
            self.faults.drop_rate > 0
            or self.faults.delay_s > 0
            or not all(isinstance(m.drive, Drive402) for m in modules)
        ):
            for msg in messages_of(batch, self.bus.channel_info):
                self.frames_in += 1
                self._through_faults(self._deliver, msg)
            return
        self.frames_in += len(batch.frames)
        with contextlib.ExitStack() as held:  # as _deliver holds each module's lock
            for module in modules:
                held.enter_context(module._lock)
            tpdos = run_cycle(
                {m.node_id or 0: m.drive for m in modules}, batch.frames, batch.sent_s
            )
        if len(tpdos):
            try:
                with self._send_lock:
                    send_frames(self.bus, tpdos)
                self.frames_out += len(tpdos)
            except can.CanError as exc:
                log.warning("bus send failed: %s", exc)

    def _through_faults(self, forward: Callable[[can.Message], None], msg: can.Message) -> None:
        """Drop ``msg``, or ``forward`` it after the fault delay: the same in either direction."""
        if self.faults.drops():
            self.frames_dropped += 1
        elif self.faults.delay_s > 0:
            self._delay.call_later(self.faults.delay_s, functools.partial(forward, msg))
        else:
            forward(msg)

    def _deliver(self, msg: can.Message) -> None:
        for module in self._reachable():
            try:
                module.on_frame(msg)
            except Exception:  # a bad frame must not stop the simulated bus
                log.exception("module %r failed on frame %s", module, msg)

    def transmit(self, module: SimModule, msg: can.Message) -> None:
        """Put a module's frame on the bus, if the module is reachable; faults apply."""
        if module in self._reachable():
            self._through_faults(self._send, msg)

    def transmit_all(self, frames: list[tuple[SimModule, can.Message]]) -> None:
        """Several modules' frames at once (a tick of their heartbeats): those of reachable
        modules in one send (one sample on the zenoh interface); with faults injected, frame
        by frame through them, as :meth:`transmit`."""
        reachable = self._reachable()
        msgs = [msg for module, msg in frames if module in reachable]
        if not msgs:
            return
        if self.faults.drop_rate > 0 or self.faults.delay_s > 0:
            for msg in msgs:
                self._through_faults(self._send, msg)
            return
        try:
            with self._send_lock:
                send_frames(self.bus, records_of(msgs))
            self.frames_out += len(msgs)
        except can.CanError as exc:
            log.warning("bus send failed: %s", exc)

    def _send(self, msg: can.Message) -> None:
        try:
            with self._send_lock:
                self.bus.send(msg)
            self.frames_out += 1
        except can.CanError as exc:
            log.warning("bus send failed: %s", exc)
