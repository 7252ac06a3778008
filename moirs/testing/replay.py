"""Replay an MCAP recording with a clock the test drives, through ``services/recorder/replay.py``.

``moirs replay`` sends a recording in real time (or as fast as it can); a test wants to say
"now play up to the plug" and look at its client in between. :class:`Replay` reads the
recording with the recorder's reader (:func:`~services.recorder.replay.iter_recording`),
keeps its rules (state keys only unless ``commands``; under the robot ``replay`` unless
``as_robot``; deletes as deletes, liveliness as tokens, through the same outlets) and sends a
message only when the test's clock passes its log time.
"""

from __future__ import annotations

import fnmatch
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import zenoh

from common.fabric import keys

# The replay's own rules and outlets, not a copy of them (CHAIN's module; the names are
# internal there, the behaviour is moirs replay's documented one).
from services.recorder.replay import (
    REPLAY_ROBOT,
    STATE,
    _Outlet,
    _retarget,
    iter_recording,
    key_class,
)

__all__ = ["Replay", "ReplayedMessage"]


@dataclass(frozen=True)
class ReplayedMessage:
    """One message of the recording: ``t_s`` after the first one, on ``key`` (retargeted)."""

    t_s: float
    key: str
    data: bytes


class Replay:
    """A recording on ``session`` that moves only when :meth:`advance` (or a sibling) is called."""

    def __init__(
        self,
        session: zenoh.Session,
        path: str | Path,
        *,
        commands: bool = False,
        as_robot: str | None = REPLAY_ROBOT,
        topics: Sequence[str] = (),
    ) -> None:
        if as_robot is not None:
            keys.validate_robot(as_robot)
        self._session = session
        self._outlets: dict[int, _Outlet] = {}
        self._entries: list[tuple[ReplayedMessage, object]] = []
        first_ns: int | None = None
        for channel, message in iter_recording(path):
            wanted = not topics or any(fnmatch.fnmatchcase(channel.topic, t) for t in topics)
            if not wanted or not (commands or key_class(channel.topic) == STATE):
                continue
            first_ns = message.log_time if first_ns is None else first_ns
            t_s = (message.log_time - first_ns) / 1e9
            key = _retarget(channel.topic, as_robot)
            self._entries.append((ReplayedMessage(t_s, key, bytes(message.data)), channel))
        self._next = 0
        #: the clock: seconds since the recording's first message (of those replayed)
        self.now_s = 0.0

    @property
    def messages(self) -> list[ReplayedMessage]:
        """Every message this replay can send, sent or not, in order."""
        return [m for m, _ in self._entries]

    @property
    def sent(self) -> list[ReplayedMessage]:
        return [m for m, _ in self._entries[: self._next]]

    @property
    def done(self) -> bool:
        return self._next >= len(self._entries)

    def _send_next(self) -> ReplayedMessage:
        message, channel = self._entries[self._next]
        outlet = self._outlets.get(id(channel))
        if outlet is None:
            outlet = self._outlets[id(channel)] = _Outlet(self._session, channel, message.key)  # type: ignore[arg-type]
        outlet.send(message.data)
        self._next += 1
        return message

    def advance_to(self, t_s: float) -> list[ReplayedMessage]:
        """Move the clock to ``t_s`` and send every message due by then; returns them."""
        if t_s < self.now_s:
            raise ValueError(f"the replay clock only goes forward: at {self.now_s} s, got {t_s}")
        out = []
        while not self.done and self._entries[self._next][0].t_s <= t_s:
            out.append(self._send_next())
        self.now_s = t_s
        return out

    def advance(self, dt_s: float) -> list[ReplayedMessage]:
        return self.advance_to(self.now_s + dt_s)

    def until(self, predicate: Callable[[ReplayedMessage], bool]) -> ReplayedMessage:
        """Send messages up to the next one for which ``predicate`` holds, and it.

        The clock moves to that message's time. ``LookupError`` if no message left matches
        (nothing is sent then).
        """
        for i in range(self._next, len(self._entries)):
            if predicate(self._entries[i][0]):
                target = self._entries[i][0]
                self.advance_to(target.t_s)  # and any others of the same log time
                return target
        raise LookupError("no message left in the recording matches")

    def until_key(self, pattern: str) -> ReplayedMessage:
        """:meth:`until` the next message on a key matching the glob ``pattern``."""
        return self.until(lambda m: fnmatch.fnmatchcase(m.key, pattern))

    def to_end(self) -> list[ReplayedMessage]:
        return self.advance_to(max(self.now_s, self._entries[-1][0].t_s if self._entries else 0))

    def close(self) -> None:
        for outlet in self._outlets.values():
            outlet.close()
        self._outlets.clear()

    def __enter__(self) -> Replay:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()
