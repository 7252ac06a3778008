"""``moirs replay FILE [--rate R] [--as ROBOT] [--commands]``: put a recording back into Zenoh.

Safe by default (issue 14: a replay once re-executed a recorded trajectory on the live arm):

- only **state** keys go out: ``bus/joint_states``, ``bus/status``, ``discovery/sequence``,
  ``model/*``, ``modules/*`` and ``scene`` (:func:`key_class`);
- under the robot name ``replay`` (``--as ROBOT``), whatever robot was recorded, so a live
  arm never sees them;
- **command** keys (``bus/trajectory``, ``bus/stop``, ``sim/*``, ``planner/*``, ``can``) and
  every other key (``alive/*``, unknown ones) go out only with ``--commands``;
- ``moirs replay`` refuses a robot name that a live actuator bus uses (its liveliness token
  ``moirs/ROBOT/alive/actuator_bus``) unless ``--i-know``.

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

from common.fabric import keys
from common.fabric.cli_types import number
from common.fabric.exceptions import MoirsError
from common.fabric.messages import LivelinessChange
from services.recorder.mcap_log import KIND_DELETE, KIND_LIVELINESS

__all__ = [
    "COMMAND",
    "OTHER",
    "REPLAY_ROBOT",
    "STATE",
    "ReplayError",
    "ReplayStats",
    "add_arguments",
    "check_target",
    "iter_recording",
    "key_class",
    "main",
    "replay",
]

log = logging.getLogger("moirs.replay")


#: the robot name a replay publishes under by default
REPLAY_ROBOT = "replay"
STATE, COMMAND, OTHER = "state", "command", "other"
_STATE_KEYS = frozenset({"bus/joint_states", "bus/status", "discovery/sequence", "scene"})
_STATE_PREFIXES = ("model/", "modules/")
_COMMAND_KEYS = frozenset({"bus/trajectory", "bus/stop", "can"})
_COMMAND_PREFIXES = ("sim/", "planner/", "can/")
#: the liveliness token of an actuator bus (services/actuator_bus/service.py SERVICE_NAME)
_BUS_TOKENS = ("actuator_bus", "actuator-bus")


class ReplayError(MoirsError):
    """A recording cannot be opened or read, or the replay would reach a live arm."""


def key_class(key: str) -> str:
    """:data:`STATE`, :data:`COMMAND` or :data:`OTHER` for a recorded moirs key."""
    parts = keys.split(key)
    if parts is None:
        return OTHER
    suffix = parts[1]
    if suffix in _STATE_KEYS or suffix.startswith(_STATE_PREFIXES):
        return STATE
    if suffix in _COMMAND_KEYS or suffix.startswith(_COMMAND_PREFIXES):
        return COMMAND
    return OTHER


def _retarget(key: str, robot: str | None) -> str:
    parts = keys.split(key)
    if robot is None or parts is None:
        return key
    return f"{keys.prefix(robot)}/{parts[1]}"


def live_buses(session: zenoh.Session, robot: str, timeout_s: float = 1.0) -> list[str]:
    """The liveliness keys of actuator buses alive on ``robot`` right now."""
    found = []
    for reply in session.liveliness().get(keys.alive_all(robot), timeout=timeout_s):
        if reply.ok is not None:
            key = str(reply.ok.key_expr)
            if key.rsplit("/", 1)[-1] in _BUS_TOKENS:
                found.append(key)
    return found


def check_target(session: zenoh.Session, robot: str, *, i_know: bool = False) -> None:
    """Raise :class:`ReplayError` if a live actuator bus uses ``robot`` (unless ``i_know``)."""
    buses = live_buses(session, robot)
    if buses and not i_know:
        raise ReplayError(
            f"robot {robot!r} has a live actuator bus ({', '.join(buses)}): a replay onto it "
            f"could move the arm. Replay under another name (--as, default "
            f"{REPLAY_ROBOT!r}), or pass --i-know"
        )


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

    def __init__(self, session: zenoh.Session, channel: Channel, topic: str) -> None:
        self.kind = channel.metadata.get("zenoh_kind", "put")
        self.topic = topic
        self._session = session
        self._token: zenoh.LivelinessToken | None = None
        self._publisher: zenoh.Publisher | None = None
        if self.kind != KIND_LIVELINESS:
            encoding = channel.metadata.get("zenoh_encoding") or "zenoh/bytes"
            self._publisher = session.declare_publisher(
                topic,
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
            self._token = self._session.liveliness().declare_token(self.topic)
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
    as_robot: str | None = REPLAY_ROBOT,
    commands: bool = False,
) -> ReplayStats:
    """Replay ``path`` on ``session``; ``topics`` are fnmatch globs of recorded topics (empty:
    every topic).

    ``rate`` scales time (2.0: twice as fast); 0 sends as fast as possible. ``stop``, if given,
    is a ``threading.Event`` checked between messages. Only state keys go out, under robot
    ``as_robot`` (None: as recorded), unless ``commands``, which sends every key. This
    function does not look for a live bus: :func:`check_target` does, as ``moirs replay``.
    """
    if as_robot is not None:
        keys.validate_robot(as_robot)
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
                wanted = wanted and (commands or key_class(channel.topic) == STATE)
                topic = _retarget(channel.topic, as_robot)
                outlet = _Outlet(session, channel, topic) if wanted else None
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
        help="replay only recorded topics matching this fnmatch glob, repeatable "
        "(e.g. 'moirs/arm/discovery/*')",
    )
    parser.add_argument(
        "--as",
        dest="as_robot",
        type=_robot,
        default=REPLAY_ROBOT,
        metavar="ROBOT",
        help=f"publish under this robot name, whatever was recorded (default {REPLAY_ROBOT!r}, "
        "so that a live arm never sees the replay)",
    )
    parser.add_argument(
        "--commands",
        action="store_true",
        help="also replay command keys (bus/trajectory, bus/stop, sim/*, planner/*, can) and "
        "every other key; by default only state keys (joint states, status, sequence, model, "
        "modules, scene)",
    )
    parser.add_argument(
        "--i-know",
        action="store_true",
        help="replay even onto a robot name a live actuator bus uses (it may move the arm)",
    )


def _robot(text: str) -> str:
    try:
        return keys.validate_robot(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def main(conf: zenoh.Config, args: argparse.Namespace) -> None:
    from common.fabric.service import Service

    if not Path(args.file).is_file():
        raise ReplayError(f"recording {args.file!r} does not exist")
    rate = 0.0 if args.fast else args.rate
    with zenoh.open(conf) as session:
        check_target(session, args.as_robot, i_know=args.i_know)
        with Service(session, args.as_robot, "replay") as service:
            stats = replay(
                session,
                args.file,
                rate=rate,
                topics=args.topics,
                stop=service.stop_event,
                as_robot=args.as_robot,
                commands=args.commands,
            )
    what = "every key" if args.commands else "state keys"
    log.info(
        "replayed %d messages (%s) as robot %r in %.2f s",
        stats.messages,
        what,
        args.as_robot,
        stats.duration_s,
    )
