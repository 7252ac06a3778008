"""A python-can interface that carries CAN frames over Zenoh: ``can.Bus(interface="zenoh")``.

Every bus on one channel (``moirs/{robot}/can`` by default) sees the frames the others send,
like nodes on one wire. This is how the simulator, discovery and the actuator bus share a
simulated bus across processes and containers, through the same router as everything else.
It is *not* python-can's ``udp_multicast``, which sends off the machine.

Keys: each CANopen function has a key under the channel, ``{channel}/{function}``
(:mod:`common.canbus.functions`: ``nmt``, ``emcy``, ``pdo``, ``sdo``, ``lss``, ``other``), and
a bus subscribes only to the functions its python-can filters can match (python-can then
applies the filters exactly). Frames sent on the bare channel key (the single key of moirs
before issue 22) are still received; ``single_key=True`` makes a bus send there, one sample
per frame, for tools that still listen only there.

Wire forms (:mod:`common.canbus.frames`): :meth:`ZenohBus.send` puts one frame per sample;
:meth:`ZenohBus.send_records` puts a cycle's frames (numpy rows) as one sample per function.
:meth:`ZenohBus.tap` hands the frames of chosen identifiers to a callback as numpy rows, one
call per sample, instead of one ``can.Message`` each: the PDO path of the actuator bus and the
simulator. The call is made by the thread that reads the bus (:meth:`recv`, e.g. canopen's
notifier or the simulator's receive loop), in order with the other frames; never on Zenoh's
own thread, which must go on receiving while a handler sends.

Zenoh session, first that applies: ``zenoh_session`` (an open session to share; not closed by
:meth:`shutdown`), ``zenoh_config`` (a ``zenoh.Config`` or a file path), else
:func:`common.fabric.zenoh_conf.make_config` from ``zenoh_mode``/``zenoh_connect``/
``zenoh_listen``, which fall back to ``$MOIRS_ZENOH_MODE``/``$MOIRS_ZENOH_CONNECT``
(comma-separated) and ``$ZENOH_CONFIG``. Multicast scouting is forced off unless a config file
turns it on. ``local_buses=False`` says no other bus shares the session on this channel: its
local samples are then not delivered at all (docs/can-protocol.md, own and foreign frames).
"""

from __future__ import annotations

import contextlib
import logging
import os
import queue
import struct
import threading
import time
from collections.abc import Callable, Iterable
from typing import Any

import can
import numpy as np
import zenoh

from common.canbus.frames import (
    ERR,
    EXT,
    RECORD,
    FrameBatch,
    decode_frame,
    decode_payload,
    encode_batch,
    encode_frame,
    encode_packed,
    messages_of,
    records_of,
    sender_of,
)
from common.canbus.functions import FUNCTION_OF_ID, FUNCTIONS, function_of, functions_for_filters
from common.fabric.exceptions import CanProtocolError
from common.fabric.zenoh_conf import make_config

__all__ = [
    "CONNECT_ENV",
    "DEFAULT_CHANNEL",
    "MODE_ENV",
    "Tap",
    "ZenohBus",
    "decode_frame",
    "encode_frame",
]

log = logging.getLogger("moirs.can.zenoh")

DEFAULT_CHANNEL = "moirs/arm/can"
CONNECT_ENV = "MOIRS_ZENOH_CONNECT"
MODE_ENV = "MOIRS_ZENOH_MODE"
_OTHER = FUNCTIONS.index("other")

TapCallback = Callable[[FrameBatch], None]


class Tap:
    """Frames of ``ids`` (standard identifiers) go to ``callback`` as numpy rows; ``on_arrival``:
    called where the sample arrives (see :meth:`ZenohBus.tap`)."""

    def __init__(self, ids: Iterable[int], callback: TapCallback, on_arrival: bool = False) -> None:
        self.ids = frozenset(int(i) for i in ids)
        bad = [i for i in self.ids if not 0 <= i < 0x800]
        if bad:
            raise ValueError(f"tap ids {sorted(bad)} are not 11-bit CAN identifiers")
        self.callback = callback
        self.on_arrival = bool(on_arrival)


def _session_config(
    zenoh_config: zenoh.Config | str | os.PathLike[str] | None,
    mode: str | None,
    connect: str | list[str] | None,
    listen: str | list[str] | None,
) -> zenoh.Config:
    if isinstance(zenoh_config, zenoh.Config):
        conf = zenoh_config
        if conf.get_json("scouting/multicast/enabled") is None:
            conf.insert_json5("scouting/multicast/enabled", "false")
        return conf
    mode = mode or os.environ.get(MODE_ENV) or None
    if connect is None and os.environ.get(CONNECT_ENV):
        connect = [e.strip() for e in os.environ[CONNECT_ENV].split(",") if e.strip()]
    as_list = lambda v: [v] if isinstance(v, str) else v  # noqa: E731
    return make_config(
        mode=mode,
        connect=as_list(connect),
        listen=as_list(listen),
        config_file=zenoh_config,
        use_env=True,
    )


class ZenohBus(can.BusABC):
    """A CAN bus whose wire is a set of Zenoh keys under ``channel``."""

    #: frames buffered for ``recv``; beyond it the oldest are dropped, like an rx overrun
    RX_QUEUE_SIZE = 65536

    def __init__(
        self,
        channel: Any = DEFAULT_CHANNEL,
        can_filters: can.typechecking.CanFilters | None = None,
        receive_own_messages: bool = False,
        zenoh_session: zenoh.Session | None = None,
        zenoh_config: zenoh.Config | str | os.PathLike[str] | None = None,
        zenoh_mode: str | None = None,
        zenoh_connect: str | list[str] | None = None,
        zenoh_listen: str | list[str] | None = None,
        fd: bool = False,
        single_key: bool = False,
        local_buses: bool = True,
        **kwargs: object,
    ) -> None:
        channel = DEFAULT_CHANNEL if channel in (None, "") else str(channel)
        try:
            zenoh.KeyExpr(channel)
        except zenoh.ZError as exc:
            raise can.CanInitializationError(
                f"zenoh CAN channel {channel!r} is not a Zenoh key expression: {exc}"
            ) from None
        if "*" in channel or "$" in channel:
            raise can.CanInitializationError(
                f"zenoh CAN channel {channel!r} must be a concrete key, without wildcards"
            )
        self.channel = channel
        self.channel_info = f"Zenoh CAN channel {channel}"
        self.receive_own_messages = bool(receive_own_messages)
        self.single_key = bool(single_key)
        self.sender_id = struct.unpack("<I", os.urandom(4))[0]
        self.overruns = 0
        self.malformed = 0
        self._can_protocol = can.CanProtocol.CAN_FD if fd else can.CanProtocol.CAN_20
        # A SimpleQueue (C), not a Queue (a Python Condition): each of the 300-400 samples a
        # second of a cell's bus crosses it, and the hand-off is a quarter cheaper.
        self._rx: queue.SimpleQueue[can.Message | tuple[Tap, FrameBatch]] = queue.SimpleQueue()
        self._own_session = zenoh_session is None
        self._lock = threading.Lock()
        self._taps: list[Tap] = []
        self._tap_of = np.full(0x800, -1, dtype=np.int16)  # id -> index into _taps
        self._subscribers: dict[str, zenoh.Subscriber[None]] = {}
        self._publishers: dict[str, zenoh.Publisher] = {}
        try:
            if zenoh_session is None:
                conf = _session_config(zenoh_config, zenoh_mode, zenoh_connect, zenoh_listen)
                zenoh_session = zenoh.open(conf)
        except (zenoh.ZError, ValueError) as exc:
            raise can.CanInitializationError(
                f"zenoh CAN bus: cannot open a session: {exc}"
            ) from None
        self.session = zenoh_session
        # With a session of its own, a bus that does not want its own frames asks Zenoh not
        # to deliver them at all. A shared session may hold other buses on the channel, so
        # it takes local frames too and the sender id tells them apart, unless the caller
        # says there are none (``local_buses=False``, every moirs service): then its own
        # cycle, 100-250 samples a second, does not wake it to be dropped (issue 22).
        alone = self._own_session or not local_buses
        skip_own = alone and not self.receive_own_messages
        self._origin = zenoh.Locality.REMOTE if skip_own else zenoh.Locality.ANY
        self._subscribe("")  # the bare channel: senders of the single-key contract
        super().__init__(channel=channel, can_filters=can_filters, **kwargs)

    # -- keys -----------------------------------------------------------------------------
    def key_of(self, function: str) -> str:
        """The Zenoh key of a CAN function on this channel ("" for the bare channel)."""
        return f"{self.channel}/{function}" if function else self.channel

    def _subscribe(self, function: str) -> None:
        if function not in self._subscribers:
            self._subscribers[function] = self.session.declare_subscriber(
                self.key_of(function), self._on_sample, allowed_origin=self._origin
            )

    def _wanted(self) -> set[str]:
        wanted = functions_for_filters(self._filters)
        for tap in self._taps:
            wanted.update(function_of(i) for i in tap.ids)
        return wanted

    def _resubscribe(self) -> None:
        with self._lock:
            wanted = self._wanted()
            for function in [f for f in self._subscribers if f and f not in wanted]:
                with contextlib.suppress(zenoh.ZError):
                    self._subscribers.pop(function).undeclare()
            for function in sorted(wanted):
                self._subscribe(function)

    def _apply_filters(self, filters: can.typechecking.CanFilters | None) -> None:
        # python-can still filters every frame exactly; the keys only keep away whole
        # functions that no filter can match.
        self._filters = filters
        self._resubscribe()

    @property
    def functions(self) -> tuple[str, ...]:
        """The CAN functions this bus subscribes to."""
        return tuple(sorted(f for f in self._subscribers if f))

    def tap(self, ids: Iterable[int], callback: TapCallback, *, on_arrival: bool = False) -> Tap:
        """Hand the frames of ``ids`` to ``callback`` (one call per sample, numpy rows of
        :data:`common.canbus.frames.RECORD`), made by the thread in :meth:`recv`, in order with
        the frames it returns; those frames are not returned.

        ``on_arrival=True``: the call is made as the sample arrives instead, by zenoh-python's
        callback thread of the frames' key (never Zenoh's own receiving thread): one thread
        wake-up and queue hand-off less per sample, 100-250 a second for a cycle's PDOs
        (issue 22). Then it is in order with the other samples of that key only, and runs
        beside :meth:`recv`'s thread: for a handler that needs no order with other frames
        (the actuator bus's TPDOs). Such a handler must never wait on a put that congestion
        control may block (this bus's own sends are BLOCK): Zenoh feeds that thread through a
        bounded channel, so it would stop Zenoh's receiving, and the router waiting on us would
        never drain our queue (a 250 Hz simulator hung so, issue 22). The actuator bus's joint
        states are put with DROP; the simulator, which answers each cycle with a blocking send,
        keeps its tap in :meth:`recv`'s thread."""
        tap = Tap(ids, callback, on_arrival)
        with self._lock:
            clash = [i for i in tap.ids if self._tap_of[i] >= 0]
            if clash:
                raise ValueError(f"CAN ids {sorted(clash)} are tapped already")
            self._taps.append(tap)
            self._index_taps()
        self._resubscribe()
        return tap

    def untap(self, tap: Tap) -> None:
        with self._lock:
            if tap in self._taps:
                self._taps.remove(tap)
                self._index_taps()

    def _index_taps(self) -> None:
        tap_of = np.full(0x800, -1, dtype=np.int16)
        for index, tap in enumerate(self._taps):
            tap_of[list(tap.ids)] = index
        self._tap_of = tap_of

    # -- receive --------------------------------------------------------------------------
    def _on_sample(self, sample: zenoh.Sample) -> None:
        payload = sample.payload.to_bytes()
        if sender_of(payload) == self.sender_id and not self.receive_own_messages:
            return  # our own, looped back by a shared session: not even decoded
        try:
            sender, frame = decode_payload(payload)
        except CanProtocolError as exc:
            self.malformed += 1
            log.warning("dropped a malformed frame on %s: %s", sample.key_expr, exc)
            return
        own = sender == self.sender_id
        if own and not self.receive_own_messages:
            return
        if isinstance(frame, can.Message):
            tap_index = -1 if frame.is_extended_id else int(self._tap_of[frame.arbitration_id])
            if tap_index < 0:
                frame.is_rx = not own
                frame.channel = self.channel
                self._queue(frame)
                return
            frame = records_of([frame])
        self._dispatch(FrameBatch(frame, sender, time.time(), sample.timestamp), own)

    def _dispatch(self, batch: FrameBatch, own: bool) -> None:
        """A sample's frames to their taps and to :meth:`recv`, in wire order: a run of one
        tap's frames is one call; a sample that mixes tapped and other frames keeps its
        order between the runs (a controlword before a SYNC counts at that SYNC)."""
        frames, taps = batch.frames, self._taps
        if not taps or not len(frames):
            self._queue_messages(frames, batch, own)
            return
        std = (frames["flags"] & (EXT | ERR)) == 0
        which = np.where(std, self._tap_of[frames["id"] & 0x7FF], -1)
        first = int(which[0])
        if (which == first).all():  # the common case: one tap's cycle, or no tap's frames
            if first < 0:
                self._queue_messages(frames, batch, own)
            else:
                self._to_tap(taps[first], batch)
            return
        for run in np.split(np.arange(len(which)), np.flatnonzero(np.diff(which)) + 1):
            index, rows = int(which[run[0]]), frames[run]
            if index < 0:
                self._queue_messages(rows, batch, own)
            else:
                self._to_tap(
                    taps[index], FrameBatch(rows, batch.sender, batch.timestamp, batch.stamp)
                )

    def _to_tap(self, tap: Tap, batch: FrameBatch) -> None:
        if not tap.on_arrival:
            self._queue((tap, batch))
        elif tap in self._taps:  # not once untapped (a sample may be in flight)
            self._call(tap, batch)

    def _queue_messages(self, frames: np.ndarray, batch: FrameBatch, own: bool) -> None:
        for msg in messages_of(FrameBatch(frames, batch.sender, batch.timestamp), self.channel):
            msg.is_rx = not own
            self._queue(msg)

    def _queue(self, msg: can.Message | tuple[Tap, FrameBatch]) -> None:
        if self._rx.qsize() >= self.RX_QUEUE_SIZE:  # full: drop the oldest, as an rx overrun
            self.overruns += 1
            with contextlib.suppress(queue.Empty):
                self._rx.get_nowait()
        self._rx.put_nowait(msg)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            wait = None if deadline is None else max(0.0, deadline - time.monotonic())
            try:
                item = self._rx.get(timeout=wait)
            except queue.Empty:
                return None, False
            if isinstance(item, can.Message):
                return item, False
            self._call(*item)

    @staticmethod
    def _call(tap: Tap, batch: FrameBatch) -> None:
        try:
            tap.callback(batch)
        except Exception:  # a bad handler must not stop the bus
            log.exception("CAN tap failed on %d frame(s)", len(batch.frames))

    # -- send -----------------------------------------------------------------------------
    def _publisher(self, function: str) -> zenoh.Publisher:
        publisher = self._publishers.get(function)
        if publisher is None:
            # Express: a frame is tiny and latency matters more than batching; BLOCK: a full
            # queue holds the sender back, as arbitration does on a real bus.
            publisher = self.session.declare_publisher(
                self.key_of(function),
                congestion_control=zenoh.CongestionControl.BLOCK,
                express=True,
            )
            self._publishers[function] = publisher
        return publisher

    def _put(self, function: str, payload: bytes) -> None:
        if self._is_shutdown:
            raise can.CanOperationError(f"zenoh CAN bus on {self.channel} is shut down")
        try:
            # stamped at the send: the time the frames are on the wire, whatever the router's
            # or the receiver's load (the simulator's drives take each SYNC at this time)
            self._publisher("" if self.single_key else function).put(
                payload, timestamp=self.session.new_timestamp()
            )
        except zenoh.ZError as exc:
            raise can.CanOperationError(f"zenoh CAN bus on {self.channel}: {exc}") from None

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        function = function_of(msg.arbitration_id, msg.is_extended_id, msg.is_error_frame)
        self._put(function, encode_frame(msg, self.sender_id))

    def send_packed(self, function: str, rows: bytes, count: int) -> None:
        """Send ``count`` :data:`~common.canbus.frames.RECORD` rows packed as bytes, all of
        CAN ``function`` (the caller knows it), as one sample (one per frame with
        ``single_key``)."""
        if self.single_key:
            self.send_records(np.frombuffer(rows, dtype=RECORD, count=count))
            return
        self._put(function, encode_packed(rows, count, self.sender_id))

    def send_records(self, frames: np.ndarray) -> None:
        """Send :data:`~common.canbus.frames.RECORD` rows, in order: one sample per CAN
        function (a cycle's RPDOs and SYNC are one sample), or one per frame with
        ``single_key``."""
        if not len(frames):
            return
        if self.single_key:
            for msg in messages_of(FrameBatch(frames, self.sender_id, 0.0)):
                self.send(msg)
            return
        std = (frames["flags"] & (EXT | ERR)) == 0
        function = np.where(std, FUNCTION_OF_ID[frames["id"] & 0x7FF], _OTHER)
        first = int(function[0])
        if (function == first).all():
            self._put(FUNCTIONS[first], encode_batch(frames, self.sender_id))
            return
        # Mixed functions: runs of one function each, so the order on every key is kept.
        cut = np.flatnonzero(np.diff(function)) + 1
        for run in np.split(np.arange(len(frames)), cut):
            self._put(FUNCTIONS[int(function[run[0]])], encode_batch(frames[run], self.sender_id))

    # -- state ----------------------------------------------------------------------------
    @property
    def state(self) -> can.BusState:
        """ERROR while a client session has no router to carry frames, else ACTIVE."""
        if self.session.is_closed():
            return can.BusState.ERROR
        if (
            self._own_session
            and not self.session.info.routers_zid()
            and not self.session.info.peers_zid()
        ):
            return can.BusState.ERROR
        return can.BusState.ACTIVE

    @state.setter
    def state(self, new_state: can.BusState) -> None:
        raise can.CanOperationError("the state of a zenoh CAN bus cannot be set")

    def shutdown(self) -> None:
        if self._is_shutdown:
            return
        super().shutdown()
        for subscriber in self._subscribers.values():
            with contextlib.suppress(zenoh.ZError):
                subscriber.undeclare()
        for publisher in self._publishers.values():
            with contextlib.suppress(zenoh.ZError):
                publisher.undeclare()
        if self._own_session and not self.session.is_closed():
            self.session.close()

    @staticmethod
    def _detect_available_configs() -> list[can.typechecking.AutoDetectedConfig]:
        return [{"interface": "zenoh", "channel": DEFAULT_CHANNEL}]
