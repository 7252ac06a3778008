"""CAN frames as numpy records, a cycle's worth at a time, and their CAN-over-Zenoh wire forms.

The PDO path of the actuator bus and the simulator packs and unpacks a whole cycle's frames in
one numpy call (:data:`RECORD`, one row per frame) instead of one ``can.Message`` per frame.
:func:`send_frames` puts such rows on any python-can bus: the ``zenoh`` interface carries them
as one Zenoh sample per CAN function (:meth:`common.canbus.zenoh_bus.ZenohBus.send_records`),
any other interface (socketcan, virtual) gets one ``can.Message`` each, as before.

Wire forms (little-endian; the format is bits 6-7 of the first byte):

- format 0, one frame, 10 + n bytes: ``flags`` (bit0 extended id, bit1 remote, bit2 error
  frame, bit3 FD, bit4 bitrate switch, bit5 error state indicator), ``sender`` u32,
  ``arbitration id`` u32, ``DLC`` u8, then the data (0..8 bytes, 0..64 for FD);
- format 1, a batch of classic frames, 7 + 14 n bytes: ``0x40``, ``sender`` u32, ``count`` u16,
  then ``count`` records of :data:`RECORD` (id u32, flags u8 as above, DLC u8, 8 data bytes,
  zero-padded). A batch keeps its frames' order, as they would follow on the wire.
"""

from __future__ import annotations

import struct
import time
from collections.abc import Iterable
from dataclasses import dataclass

import can
import numpy as np

from common.fabric.exceptions import CanProtocolError
from common.fabric.ordering import wall_s_of

__all__ = [
    "BATCH_FORMAT",
    "RECORD",
    "FrameBatch",
    "decode_frame",
    "decode_payload",
    "encode_batch",
    "encode_frame",
    "encode_packed",
    "messages_of",
    "records",
    "records_of",
    "send_frames",
    "send_rows",
    "sender_of",
]

#: one classic CAN frame: identifier, flags (as in format 0), DLC, data zero-padded to 8 bytes
RECORD = np.dtype([("id", "<u4"), ("flags", "u1"), ("dlc", "u1"), ("data", "u1", (8,))])
BATCH_FORMAT = 1
_HEADER = struct.Struct("<BIIB")
_BATCH_HEADER = struct.Struct("<BIH")
EXT, RTR, ERR, FD, BRS, ESI = (1 << i for i in range(6))
_FORMAT_SHIFT = 6
_FD_LENGTHS = frozenset((0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64))


@dataclass(frozen=True, slots=True)
class FrameBatch:
    """Frames that arrived in one sample: :data:`RECORD` rows, the sender's id, when (s)."""

    frames: np.ndarray
    sender: int
    timestamp: float
    #: the sample's timestamp (a ``zenoh.Timestamp``): the sender's when it was put, else
    #: the router's when it arrived there
    stamp: object | None = None

    @property
    def sent_s(self) -> float | None:
        """When the frames were sent (UNIX s), however late this process took them; None
        without a stamp. Computed when asked: only the simulator's drives need it."""
        return None if self.stamp is None else wall_s_of(self.stamp)  # type: ignore[arg-type]


def records(ids: np.ndarray | Iterable[int], payloads: np.ndarray, dlc: int) -> np.ndarray:
    """Rows for standard-id data frames of ``dlc`` bytes each; ``payloads``: ``(n, dlc)`` u8."""
    ids = np.asarray(ids, dtype="<u4")
    out = np.zeros(len(ids), dtype=RECORD)
    out["id"] = ids
    out["dlc"] = dlc
    if dlc:
        out["data"][:, :dlc] = payloads
    return out


def _flags_of(msg: can.Message) -> int:
    return (
        (EXT if msg.is_extended_id else 0)
        | (RTR if msg.is_remote_frame else 0)
        | (ERR if msg.is_error_frame else 0)
        | (FD if msg.is_fd else 0)
        | (BRS if msg.bitrate_switch else 0)
        | (ESI if msg.error_state_indicator else 0)
    )


def records_of(msgs: Iterable[can.Message]) -> np.ndarray:
    """Rows of classic frames (an FD frame does not fit a row: CanProtocolError)."""
    msgs = list(msgs)
    out = np.zeros(len(msgs), dtype=RECORD)
    for i, msg in enumerate(msgs):
        if msg.is_fd:
            raise CanProtocolError(f"an FD frame (id 0x{msg.arbitration_id:X}) is not batched")
        data = b"" if msg.is_remote_frame else bytes(msg.data)
        row = out[i]
        row["id"], row["flags"], row["dlc"] = msg.arbitration_id, _flags_of(msg), msg.dlc
        row["data"][: len(data)] = np.frombuffer(data, dtype=np.uint8)
    return out


def messages_of(batch: FrameBatch, channel: str | None = None) -> list[can.Message]:
    """One ``can.Message`` per row (for python-can users of a batch)."""
    out = []
    for can_id, flags, dlc, data in batch.frames.tolist():
        remote = bool(flags & RTR)
        out.append(
            can.Message(
                timestamp=batch.timestamp,
                arbitration_id=can_id,
                is_extended_id=bool(flags & EXT),
                is_remote_frame=remote,
                is_error_frame=bool(flags & ERR),
                dlc=dlc if remote else None,
                data=None if remote else bytes(data[:dlc]),
                is_rx=True,
                channel=channel,
                check=False,
            )
        )
    return out


def encode_frame(msg: can.Message, sender_id: int) -> bytes:
    """The format-0 wire form of ``msg``."""
    data = b"" if msg.is_remote_frame else bytes(msg.data)
    return _HEADER.pack(_flags_of(msg), sender_id, msg.arbitration_id, msg.dlc) + data


def encode_batch(frames: np.ndarray, sender_id: int) -> bytes:
    """The format-1 wire form of :data:`RECORD` rows."""
    if frames.dtype != RECORD:
        frames = frames.astype(RECORD)
    return encode_packed(frames.tobytes(), len(frames), sender_id)


def encode_packed(rows: bytes, count: int, sender_id: int) -> bytes:
    """The format-1 wire form of ``count`` :data:`RECORD` rows already packed as bytes."""
    return _BATCH_HEADER.pack(BATCH_FORMAT << _FORMAT_SHIFT, sender_id, count) + rows


def decode_frame(payload: bytes) -> tuple[int, can.Message]:
    """``(sender_id, message)`` of a format-0 frame; :class:`CanProtocolError` if malformed."""
    if len(payload) < _HEADER.size:
        raise CanProtocolError(
            f"CAN-over-Zenoh frame of {len(payload)} bytes is shorter than its "
            f"{_HEADER.size}-byte header"
        )
    flags, sender, can_id, dlc = _HEADER.unpack_from(payload)
    data = payload[_HEADER.size :]
    if flags >> _FORMAT_SHIFT:
        raise CanProtocolError(
            f"CAN-over-Zenoh frame format {flags >> _FORMAT_SHIFT} is unknown to decode_frame "
            "(expected 0, a single frame; format 1, a batch, is decode_payload's)"
        )
    extended, fd = bool(flags & EXT), bool(flags & FD)
    if can_id >= (1 << (29 if extended else 11)):
        raise CanProtocolError(
            f"arbitration id 0x{can_id:X} does not fit a {'29' if extended else '11'}-bit id"
        )
    if (len(data) not in _FD_LENGTHS) if fd else len(data) > 8:
        raise CanProtocolError(
            f"{len(data)} data bytes is not a valid {'FD' if fd else 'CAN'} length"
        )
    remote = bool(flags & RTR)
    msg = can.Message(
        timestamp=time.time(),
        arbitration_id=can_id,
        is_extended_id=extended,
        is_remote_frame=remote,
        is_error_frame=bool(flags & ERR),
        is_fd=fd,
        bitrate_switch=bool(flags & BRS),
        error_state_indicator=bool(flags & ESI),
        dlc=dlc if remote else None,
        data=None if remote else data,
        is_rx=True,
        check=False,
    )
    return sender, msg


def sender_of(payload: bytes) -> int | None:
    """The sender id of a payload of either format, without decoding it (None if too short):
    a bus drops its own frames before any other work."""
    return int.from_bytes(payload[1:5], "little") if len(payload) >= 5 else None


def decode_payload(payload: bytes) -> tuple[int, can.Message | np.ndarray]:
    """``(sender_id, frame)`` of either format: a ``can.Message`` (format 0) or
    :data:`RECORD` rows (format 1). :class:`CanProtocolError` if the payload is malformed."""
    if not payload:
        raise CanProtocolError("empty CAN-over-Zenoh payload")
    fmt = payload[0] >> _FORMAT_SHIFT
    if fmt == 0:
        return decode_frame(payload)
    if fmt != BATCH_FORMAT:
        raise CanProtocolError(f"CAN-over-Zenoh frame format {fmt} is unknown (expected 0 or 1)")
    if len(payload) < _BATCH_HEADER.size:
        raise CanProtocolError(f"CAN-over-Zenoh batch of {len(payload)} bytes has no header")
    _, sender, count = _BATCH_HEADER.unpack_from(payload)
    if len(payload) != _BATCH_HEADER.size + count * RECORD.itemsize:
        raise CanProtocolError(
            f"CAN-over-Zenoh batch of {count} frames has {len(payload)} bytes (expected "
            f"{_BATCH_HEADER.size + count * RECORD.itemsize})"
        )
    frames = np.frombuffer(payload, dtype=RECORD, count=count, offset=_BATCH_HEADER.size)
    if not count:
        return sender, frames
    flags = frames["flags"]
    if int(frames["dlc"].max()) > 8 or int(flags.max()) & FD:
        raise CanProtocolError("a CAN-over-Zenoh batch holds an FD frame or a DLC over 8")
    # the common case, standard ids only, in one reduction
    limit = np.where((flags & EXT) != 0, 1 << 29, 1 << 11) if int(flags.max()) & EXT else 1 << 11
    if (frames["id"] >= limit).any():
        raise CanProtocolError("a CAN-over-Zenoh batch holds an id too long for its format")
    return sender, frames


def send_rows(bus: can.BusABC, rows: bytes, count: int, function: str) -> None:
    """Put ``count`` :data:`RECORD` rows packed as bytes (``struct`` ``"<IBB8s"`` each), all of
    CAN ``function``: one sample on the zenoh interface with no numpy on the way (the bus's
    cycle: numpy's per-call cost, small when warm, was most of a cycle's 0.5 ms of CPU in a
    process that wakes every 10 ms); on other interfaces as :func:`send_frames`."""
    send_packed = getattr(bus, "send_packed", None)
    if send_packed is not None:
        send_packed(function, rows, count)
        return
    send_frames(bus, np.frombuffer(rows, dtype=RECORD, count=count))


def send_frames(bus: can.BusABC, frames: np.ndarray) -> None:
    """Put :data:`RECORD` rows on ``bus``: in one sample per CAN function where the interface
    batches (``send_records``), else one ``bus.send`` per frame, in order."""
    send_records = getattr(bus, "send_records", None)
    if send_records is not None:
        send_records(frames)
        return
    for msg in messages_of(FrameBatch(frames, 0, 0.0)):
        msg.is_rx = False
        bus.send(msg)
