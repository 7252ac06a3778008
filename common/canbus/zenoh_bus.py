"""A python-can interface that carries CAN frames over Zenoh: ``can.Bus(interface="zenoh")``.

Every bus on one channel (a Zenoh key expression, ``moirs/{robot}/can`` by default) sees the
frames the others send, like nodes on one wire. This is how the simulator, discovery and the
actuator bus share a simulated bus across processes and containers, through the same router as
everything else. It is *not* python-can's ``udp_multicast``, which sends off the machine.

Frame encoding (one Zenoh put per frame, little-endian, 10 + len(data) bytes)::

    offset size field
    0      1    flags: bit0 extended id, bit1 remote, bit2 error frame, bit3 FD,
                bit4 bitrate switch, bit5 error state indicator, bits 6-7 format (0)
    1      4    sender id: random per bus instance, so a bus can skip its own frames
    5      4    arbitration id (11 or 29 bits)
    9      1    DLC (for a remote frame the requested length; data is then empty)
    10     n    data, 0..8 bytes (0..64 for FD)

Zenoh session, first that applies: ``zenoh_session`` (an open session to share; not closed by
:meth:`shutdown`), ``zenoh_config`` (a ``zenoh.Config`` or a file path), else
:func:`common.fabric.zenoh_conf.make_config` from ``zenoh_mode``/``zenoh_connect``/
``zenoh_listen``, which
fall back to ``$MOIRS_ZENOH_MODE``/``$MOIRS_ZENOH_CONNECT`` (comma-separated) and
``$ZENOH_CONFIG``. Multicast scouting is forced off unless a config file turns it on.
"""

from __future__ import annotations

import contextlib
import logging
import os
import queue
import struct
import time
from typing import Any

import can
import zenoh

from common.fabric.exceptions import CanProtocolError
from common.fabric.zenoh_conf import make_config

__all__ = ["CONNECT_ENV", "DEFAULT_CHANNEL", "MODE_ENV", "ZenohBus", "decode_frame", "encode_frame"]

log = logging.getLogger("moirs.can.zenoh")

DEFAULT_CHANNEL = "moirs/arm/can"
CONNECT_ENV = "MOIRS_ZENOH_CONNECT"
MODE_ENV = "MOIRS_ZENOH_MODE"

_HEADER = struct.Struct("<BIIB")
_EXT, _RTR, _ERR, _FD, _BRS, _ESI = (1 << i for i in range(6))
_FORMAT_MASK = 0xC0
_FD_LENGTHS = frozenset((0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64))


def encode_frame(msg: can.Message, sender_id: int) -> bytes:
    """The wire form of ``msg`` (see the module docstring)."""
    flags = (
        (_EXT if msg.is_extended_id else 0)
        | (_RTR if msg.is_remote_frame else 0)
        | (_ERR if msg.is_error_frame else 0)
        | (_FD if msg.is_fd else 0)
        | (_BRS if msg.bitrate_switch else 0)
        | (_ESI if msg.error_state_indicator else 0)
    )
    data = b"" if msg.is_remote_frame else bytes(msg.data)
    return _HEADER.pack(flags, sender_id, msg.arbitration_id, msg.dlc) + data


def decode_frame(payload: bytes) -> tuple[int, can.Message]:
    """``(sender_id, message)`` of a wire frame; :class:`CanProtocolError` if it is malformed."""
    if len(payload) < _HEADER.size:
        raise CanProtocolError(
            f"CAN-over-Zenoh frame of {len(payload)} bytes is shorter than its "
            f"{_HEADER.size}-byte header"
        )
    flags, sender, can_id, dlc = _HEADER.unpack_from(payload)
    data = payload[_HEADER.size :]
    if flags & _FORMAT_MASK:
        raise CanProtocolError(f"CAN-over-Zenoh frame format {flags >> 6} is unknown (expected 0)")
    extended, fd = bool(flags & _EXT), bool(flags & _FD)
    if can_id >= (1 << (29 if extended else 11)):
        raise CanProtocolError(
            f"arbitration id 0x{can_id:X} does not fit a {'29' if extended else '11'}-bit id"
        )
    if (len(data) not in _FD_LENGTHS) if fd else len(data) > 8:
        raise CanProtocolError(
            f"{len(data)} data bytes is not a valid {'FD' if fd else 'CAN'} length"
        )
    remote = bool(flags & _RTR)
    msg = can.Message(
        timestamp=time.time(),
        arbitration_id=can_id,
        is_extended_id=extended,
        is_remote_frame=remote,
        is_error_frame=bool(flags & _ERR),
        is_fd=fd,
        bitrate_switch=bool(flags & _BRS),
        error_state_indicator=bool(flags & _ESI),
        dlc=dlc if remote else None,
        data=None if remote else data,
        is_rx=True,
        check=False,
    )
    return sender, msg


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
    """A CAN bus whose wire is a Zenoh key expression (``channel``)."""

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
        **kwargs: object,
    ) -> None:
        channel = DEFAULT_CHANNEL if channel in (None, "") else str(channel)
        try:
            key = zenoh.KeyExpr(channel)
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
        self.sender_id = struct.unpack("<I", os.urandom(4))[0]
        self.overruns = 0
        self.malformed = 0
        self._can_protocol = can.CanProtocol.CAN_FD if fd else can.CanProtocol.CAN_20
        self._rx: queue.Queue[can.Message] = queue.Queue(self.RX_QUEUE_SIZE)
        self._own_session = zenoh_session is None
        try:
            if zenoh_session is None:
                conf = _session_config(zenoh_config, zenoh_mode, zenoh_connect, zenoh_listen)
                zenoh_session = zenoh.open(conf)
        except (zenoh.ZError, ValueError) as exc:
            raise can.CanInitializationError(
                f"zenoh CAN bus: cannot open a session: {exc}"
            ) from None
        self.session = zenoh_session
        # Express: a CAN frame is tiny and latency matters more than batching; BLOCK: a full
        # queue holds the sender back, as arbitration does on a real bus, rather than losing frames.
        self._publisher = self.session.declare_publisher(
            key, congestion_control=zenoh.CongestionControl.BLOCK, express=True
        )
        # With a session of its own, a bus that does not want its own frames asks Zenoh not
        # to deliver them at all: at 500 Hz that is half the frames this process would decode.
        # A shared session may hold other buses on the channel, so it takes local frames too
        # and the sender id tells them apart.
        skip_own = self._own_session and not self.receive_own_messages
        self._subscriber = self.session.declare_subscriber(
            key,
            self._on_sample,
            allowed_origin=zenoh.Locality.REMOTE if skip_own else zenoh.Locality.ANY,
        )
        super().__init__(channel=channel, can_filters=can_filters, **kwargs)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        try:
            sender, msg = decode_frame(sample.payload.to_bytes())
        except CanProtocolError as exc:
            self.malformed += 1
            log.warning("dropped a malformed frame on %s: %s", self.channel, exc)
            return
        if sender == self.sender_id:
            if not self.receive_own_messages:
                return
            msg.is_rx = False
        msg.channel = self.channel
        try:
            self._rx.put_nowait(msg)
        except queue.Full:
            self.overruns += 1
            try:
                self._rx.get_nowait()
                self._rx.put_nowait(msg)
            except (queue.Empty, queue.Full):
                pass

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        try:
            return self._rx.get(timeout=timeout), False
        except queue.Empty:
            return None, False

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self._is_shutdown:
            raise can.CanOperationError(f"zenoh CAN bus on {self.channel} is shut down")
        try:
            self._publisher.put(encode_frame(msg, self.sender_id))
        except zenoh.ZError as exc:
            raise can.CanOperationError(f"zenoh CAN bus on {self.channel}: {exc}") from None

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
        for entity in (self._subscriber, self._publisher):
            with contextlib.suppress(zenoh.ZError):
                entity.undeclare()
        if self._own_session and not self.session.is_closed():
            self.session.close()

    @staticmethod
    def _detect_available_configs() -> list[can.typechecking.AutoDetectedConfig]:
        return [{"interface": "zenoh", "channel": DEFAULT_CHANNEL}]
