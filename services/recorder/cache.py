"""The last seconds of the wire, kept outside the recorder so that a restarted one catches up.

A SIGKILLed recorder loses what it had not flushed (up to ``flush_interval_s``) and everything
until its successor subscribes again (3-4 s under ``moirs up``: issue 21). :class:`RecentCache`
runs in a process that is not killed with it, the supervisor (``moirs up``, which hosts the
router), and keeps every sample under ``moirs/{robot}/**`` (CAN excluded, as the recorder
excludes it) of the last :attr:`RecentCache.WINDOW_S` (30) seconds. It answers queries on

    ``moirs/{robot}/recorder/cache/**?since_ns=NS``

with one reply per cached sample received after ``NS`` (wall-clock ns), in order, on the key
``moirs/{robot}/recorder/cache/{original key}`` with the original payload and encoding; a
delete is a delete reply. The reply's attachment is JSON: ``{"log_time_ns", "publish_time_ns"}``,
the cache's receive time and the sample's Zenoh timestamp.

A recorder that starts a part after the first (``NAME.1.mcap``: its predecessor died) reads
the newest log time its predecessor flushed (:func:`last_log_time_ns`, with the streaming
reader, which needs no summary) and asks for everything after it (:func:`catch_up`).
"""

from __future__ import annotations

import collections
import json
import logging
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import zenoh
from mcap.exceptions import McapError
from mcap.records import Message
from mcap.stream_reader import StreamReader

from common.fabric import keys
from common.fabric.closing import Closing

__all__ = ["CACHE_SUFFIX", "CachedSample", "RecentCache", "catch_up", "last_log_time_ns"]

log = logging.getLogger("moirs.recorder.cache")

CACHE_SUFFIX = "recorder/cache"


@dataclass(frozen=True, slots=True)
class CachedSample:
    key: str
    payload: bytes
    encoding: str
    delete: bool
    log_time_ns: int
    publish_time_ns: int


def _excluded(key: str) -> bool:
    parts = key.split("/")
    return len(parts) >= 3 and parts[2] == "can"


class RecentCache(Closing):
    """Every sample of ``robot`` of the last ``window_s`` seconds, served to recorders."""

    #: long enough for a restart of the recorder on a loaded machine (15-20 s measured)
    WINDOW_S = 30.0
    #: bound on the cached payload bytes; the oldest go first beyond it
    MAX_BYTES = 256 * 1024 * 1024

    def __init__(self, session: zenoh.Session, robot: str, window_s: float = WINDOW_S) -> None:
        self.robot = robot
        self.window_ns = int(window_s * 1e9)
        self.evicted_early = 0  # samples dropped for the byte bound, before their window ended
        self._ring: collections.deque[CachedSample] = collections.deque()
        self._bytes = 0
        self._lock = threading.Lock()
        self._prefix = f"{keys.ROOT}/{robot}/{CACHE_SUFFIX}"
        self._sub = session.declare_subscriber(keys.robot_all(robot), self._on_sample)
        self._queryable = session.declare_queryable(f"{self._prefix}/**", self._on_query)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        if _excluded(key):
            return
        now = time.time_ns()
        stamp = sample.timestamp
        entry = CachedSample(
            key,
            sample.payload.to_bytes(),
            str(sample.encoding),
            sample.kind == zenoh.SampleKind.DELETE,
            now,
            stamp.get_time_as_ntp64().as_nanos() if stamp else now,
        )
        with self._lock:
            self._ring.append(entry)
            self._bytes += len(entry.payload)
            while self._ring and (
                now - self._ring[0].log_time_ns > self.window_ns or self._bytes > self.MAX_BYTES
            ):
                old = self._ring.popleft()
                self._bytes -= len(old.payload)
                if now - old.log_time_ns <= self.window_ns:
                    self.evicted_early += 1

    def since(self, since_ns: int) -> list[CachedSample]:
        """The cached samples received after ``since_ns``, oldest first."""
        with self._lock:
            return [e for e in self._ring if e.log_time_ns > since_ns]

    def _on_query(self, query: zenoh.Query) -> None:
        try:
            since_ns = int(query.parameters.get("since_ns") or 0)
        except ValueError:
            query.reply_err(f"since_ns={query.parameters.get('since_ns')!r}: expected integer ns")
            return
        for entry in self.since(since_ns):
            key = f"{self._prefix}/{entry.key}"
            attachment = json.dumps(
                {"log_time_ns": entry.log_time_ns, "publish_time_ns": entry.publish_time_ns}
            ).encode()
            if entry.delete:
                query.reply_del(key, attachment=attachment)
            else:
                query.reply(
                    key,
                    entry.payload,
                    encoding=zenoh.Encoding(entry.encoding),
                    attachment=attachment,
                )

    def close(self) -> None:
        self._queryable.undeclare()
        self._sub.undeclare()


def last_log_time_ns(path: str | Path) -> int | None:
    """The newest log time in a recording, complete or cut off by a kill; None if none."""
    newest: int | None = None
    try:
        with Path(path).open("rb") as stream:
            for record in StreamReader(stream).records:
                if isinstance(record, Message):
                    newest = record.log_time if newest is None else max(newest, record.log_time)
    except (McapError, OSError, EOFError, ValueError, KeyError) as exc:
        log.debug("%s read up to its damage: %s", path, exc)
    except Exception as exc:  # the reader's struct errors on a torn record
        log.debug("%s read up to its damage: %s", path, exc)
    return newest


def catch_up(
    session: zenoh.Session, root: str, since_ns: int, timeout_s: float = 5.0
) -> Iterator[CachedSample]:
    """What the cache under ``root`` (``moirs/{robot}`` or ``moirs/*``) holds after ``since_ns``.

    Yields nothing when no cache answers (a recorder run without ``moirs up``)."""
    prefix_parts = len(root.split("/")) + len(CACHE_SUFFIX.split("/"))
    selector = f"{root}/{CACHE_SUFFIX}/**?since_ns={since_ns}"
    # No consolidation: every sample of a key is its own reply, not only the latest.
    replies = session.get(selector, timeout=timeout_s, consolidation=zenoh.ConsolidationMode.NONE)
    for reply in replies:
        sample = reply.ok
        if sample is None:
            log.warning("the recorder cache refused: %s", reply.err)
            continue
        key = "/".join(str(sample.key_expr).split("/")[prefix_parts:])
        times = json.loads(sample.attachment.to_bytes()) if sample.attachment else {}
        log_ns = int(times.get("log_time_ns", 0))
        yield CachedSample(
            key,
            sample.payload.to_bytes(),
            str(sample.encoding),
            sample.kind == zenoh.SampleKind.DELETE,
            log_ns,
            int(times.get("publish_time_ns", log_ns)),
        )
