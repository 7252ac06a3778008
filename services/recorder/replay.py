"""``moirs replay FILE [--rate R]``: put a recording back into a Zenoh network.

Messages go out in log-time order with their original spacing divided by ``rate``
(``--rate 0`` or ``--fast``: as fast as possible), each with the Zenoh encoding it was
recorded with, and with congestion control BLOCK so that nothing is dropped on the way.
Deletes are replayed as deletes, and a recorded liveliness change declares or undeclares a
token on the same key. A recording cut short by a crash is read with the streaming reader.
"""

from __future__ import annotations

import argparse
import fnmatch
import logging
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import zenoh
from mcap.exceptions import McapError
from mcap.reader import McapReader, NonSeekingReader, SeekingReader
from mcap.records import Channel, Message

from common.fabric.cli_types import number
from common.fabric.exceptions import MoirsError
from common.fabric.messages import LivelinessChange
from services.recorder.mcap_log import KIND_DELETE, KIND_LIVELINESS

__all__ = ["ReplayError", "ReplayStats", "add_arguments", "iter_recording", "main", "replay"]

log = logging.getLogger("moirs.replay")


class ReplayError(MoirsError):
    """A recording cannot be opened or read."""


@dataclass(frozen=True)
class ReplayStats:
    messages: int
    duration_s: float


def iter_recording(path: str | Path) -> Iterator[tuple[Channel, Message]]:
    """``(channel, message)`` pairs in log-time order; a cut-off file is read as far as it goes."""
    path = Path(path)
    if not path.is_file():
        raise ReplayError(f"recording {str(path)!r} does not exist")
    with path.open("rb") as stream:
        try:
            reader: McapReader = SeekingReader(stream)
            summary = reader.get_summary()
        except (McapError, ValueError, EOFError) as exc:
            log.debug("no summary in %s (%s): streaming", path, exc)
            summary = None
        if summary is None:
            stream.seek(0)
            reader = NonSeekingReader(stream)
        try:
            # A streamed file is already in log-time order (one writer thread wrote it), and
            # sorting it would load everything before the first message goes out.
            ordered = summary is not None
            for _schema, channel, message in reader.iter_messages(log_time_order=ordered):
                yield channel, message
        except (McapError, EOFError) as exc:
            log.warning("%s ends early (%s); replayed what was readable", path, exc)


class _Outlet:
    """Where one recorded channel goes: a publisher, or a liveliness token slot."""

    def __init__(self, session: zenoh.Session, channel: Channel) -> None:
        self.kind = channel.metadata.get("zenoh_kind", "put")
        self.topic = channel.topic
        self._session = session
        self._token: zenoh.LivelinessToken | None = None
        self._publisher: zenoh.Publisher | None = None
        if self.kind != KIND_LIVELINESS:
            encoding = channel.metadata.get("zenoh_encoding") or "zenoh/bytes"
            self._publisher = session.declare_publisher(
                channel.topic,
                encoding=zenoh.Encoding(encoding),
                congestion_control=zenoh.CongestionControl.BLOCK,
            )

    def send(self, data: bytes) -> None:
        if self._publisher is not None:
            if self.kind == KIND_DELETE:
                self._publisher.delete()
            else:
                self._publisher.put(data)
            return
        change = LivelinessChange.from_json(data)
        if change.alive and self._token is None:
            self._token = self._session.liveliness().declare_token(change.key)
        elif not change.alive and self._token is not None:
            self._token.undeclare()
            self._token = None

    def close(self) -> None:
        if self._publisher is not None:
            self._publisher.undeclare()
        if self._token is not None:
            self._token.undeclare()


def replay(
    session: zenoh.Session,
    path: str | Path,
    *,
    rate: float = 1.0,
    topics: Sequence[str] = (),
    stop: object = None,
) -> ReplayStats:
    """Replay ``path`` on ``session``; ``topics`` are fnmatch globs (empty: every topic).

    ``rate`` scales time (2.0: twice as fast); 0 sends as fast as possible. ``stop``, if given,
    is a ``threading.Event`` checked between messages.
    """
    if rate < 0:
        raise ReplayError(f"replay rate must be >= 0, got {rate}")
    outlets: dict[int, _Outlet | None] = {}
    sent = 0
    start_wall = time.monotonic()
    first_log_ns: int | None = None
    try:
        for channel, message in iter_recording(path):
            if stop is not None and stop.is_set():  # type: ignore[attr-defined]
                break
            outlet = outlets.get(channel.id, ...)
            if outlet is ...:
                wanted = not topics or any(fnmatch.fnmatchcase(channel.topic, t) for t in topics)
                outlet = _Outlet(session, channel) if wanted else None
                outlets[channel.id] = outlet
            if outlet is None:
                continue
            if first_log_ns is None:
                first_log_ns = message.log_time
                start_wall = time.monotonic()
            if rate > 0:
                due = start_wall + (message.log_time - first_log_ns) / 1e9 / rate
                delay = due - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
            outlet.send(message.data)
            sent += 1
    finally:
        for outlet in outlets.values():
            if outlet is not None:
                outlet.close()
    return ReplayStats(messages=sent, duration_s=time.monotonic() - start_wall)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("file", metavar="FILE", help="MCAP recording to replay")
    parser.add_argument(
        "--rate",
        type=number("rate", "(0: as fast as possible)", minimum=0),
        default=1.0,
        metavar="R",
        help="time scale: 2 replays twice as fast, 0 as fast as possible (default: 1)",
    )
    parser.add_argument("--fast", action="store_true", help="as fast as possible (--rate 0)")
    parser.add_argument(
        "--topics",
        action="append",
        default=[],
        metavar="GLOB",
        help="replay only topics matching this fnmatch glob, repeatable "
        "(e.g. 'moirs/arm/discovery/*')",
    )


def main(conf: zenoh.Config, args: argparse.Namespace) -> None:
    from common.fabric.service import Service

    if not Path(args.file).is_file():
        raise ReplayError(f"recording {args.file!r} does not exist")
    rate = 0.0 if args.fast else args.rate
    with zenoh.open(conf) as session, Service(session, args.robot, "replay") as service:
        stats = replay(session, args.file, rate=rate, topics=args.topics, stop=service.stop_event)
    log.info("replayed %d messages in %.2f s", stats.messages, stats.duration_s)
