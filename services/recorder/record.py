"""``moirs record``: every Zenoh sample under ``moirs/**`` and every liveliness change, to MCAP.

Throughput: Python callbacks cost a GIL round trip per sample, so the subscribers use Zenoh
FIFO channels instead and one writer thread drains them in batches. A full FIFO blocks the
Zenoh side (back pressure, no loss) rather than dropping.

Crash safety: the writer ends its chunk every ``flush_interval_s`` (default 0.5 s), so a
SIGKILL loses at most that much plus what sat in the FIFO; ``moirs record --recover`` turns
the truncated file into a valid indexed one. A file is never overwritten: a recorder
restarted on the same ``-o NAME.mcap`` writes ``NAME.1.mcap`` and so on (:mod:`.files`).
Such a restarted recorder first catches up on what its predecessor missed: everything after
the newest message in the previous part, from the cache ``moirs up`` keeps (:mod:`.cache`).

Lag: the recorder reports on ``status/recorder`` (``ready``), with ``lag_s`` (wall clock minus
the Zenoh timestamp of the last sample written) and ``caught_up`` in its details. It never
sheds: a full FIFO holds Zenoh back instead.
"""

from __future__ import annotations

import argparse
import fnmatch
import logging
import threading
import time
from dataclasses import dataclass
from datetime import UTC, datetime

import zenoh

from common.fabric import keys
from common.fabric.cli_types import number
from common.fabric.lifecycle import StatusReporter
from common.fabric.service import Service
from services.recorder.cache import CachedSample, catch_up, last_log_time_ns
from services.recorder.files import claim, is_complete, run_files
from services.recorder.foxglove import FoxgloveRecording
from services.recorder.mcap_log import KIND_PUT, McapLog

__all__ = ["Recorder", "RecorderOptions", "add_arguments", "default_output", "main"]

log = logging.getLogger("moirs.recorder")

SERVICE_NAME = "recorder"
_BATCH = 4096
_IDLE_SLEEP_S = 0.002
#: queryables of state that is put on change only, asked once when a recording starts
_STATE_QUERIES = ("discovery/sequence", "model/*", "scene", "bus/status")
_STATE_TIMEOUT_S = 2.0


@dataclass(frozen=True)
class RecorderOptions:
    """``key_expr``: what to subscribe to; ``exclude``: fnmatch globs of keys not to write."""

    output: str
    key_expr: str = keys.all_robots()
    exclude: tuple[str, ...] = ("moirs/*/can", "moirs/*/can/*")
    flush_interval_s: float = 0.5
    chunk_size: int = 1024 * 1024
    fifo_capacity: int = 1 << 16
    #: also write Foxglove transforms and scenes (services/recorder/foxglove.py; issue 15);
    #: ``moirs record`` turns it on unless ``--no-foxglove``
    foxglove: bool = False


def default_output(robot: str) -> str:
    return f"moirs-{robot}-{datetime.now(UTC).strftime('%Y%m%d-%H%M%S')}.mcap"


class Recorder:
    """Subscribes on ``session`` and writes to an MCAP file from its own thread.

    ``start()`` returns once the subscribers are declared; ``stop()`` drains what arrived,
    writes the summary and closes the file.
    """

    def __init__(self, session: zenoh.Session, options: RecorderOptions) -> None:
        self._session = session
        self.options = options
        # never overwrite: a restart after a crash continues in NAME.1.mcap, NAME.2.mcap ...
        self.output, self._log = claim(
            options.output, lambda name: McapLog(name, chunk_size=options.chunk_size)
        )
        # key -> channel id, or -1 for an excluded key; per (key, encoding, kind) in McapLog
        self._excluded: dict[str, bool] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="mcap-writer", daemon=True)
        self._samples: zenoh.Subscriber[zenoh.handlers.Handler[zenoh.Sample]] | None = None
        self._tokens: zenoh.Subscriber[zenoh.handlers.Handler[zenoh.Sample]] | None = None
        self.error: BaseException | None = None
        #: samples written from the cache at start (a restart after a crash), and their span
        self.caught_up = 0
        self.caught_up_s = 0.0
        #: wall-clock minus Zenoh timestamp of the last sample written, s
        self.lag_s = 0.0
        self._subscribed_ns = 0
        # issue 15: Foxglove channels derived from the recorded samples
        # issue 15: Foxglove channels derived from the recorded samples
        self.foxglove = FoxgloveRecording() if options.foxglove else None
        # the current state and the catch-up, once fetched; written by the writer thread
        self._early: tuple[list[zenoh.Sample], list[CachedSample]] | None = None
        self._early_done = False

    @property
    def message_count(self) -> int:
        return self._log.message_count

    def start(self) -> Recorder:
        capacity = self.options.fifo_capacity
        self._samples = self._session.declare_subscriber(
            self.options.key_expr, zenoh.handlers.FifoChannel(capacity)
        )
        self._tokens = self._session.liveliness().declare_subscriber(
            self.options.key_expr, zenoh.handlers.FifoChannel(1024), history=True
        )
        self._subscribed_ns = time.time_ns()
        threading.Thread(target=self._fetch_early, name="recorder-early", daemon=True).start()
        self._thread.start()
        return self

    def _root(self) -> str | None:
        if not self.options.key_expr.endswith("/**"):
            return None  # a custom selection: no state keys to derive from it
        root = self.options.key_expr.removesuffix("/**")
        return f"{keys.ROOT}/*" if root == keys.ROOT else root

    def _fetch_catch_up(self, subscribed_ns: int) -> list[CachedSample]:
        """After a crash, what the cache holds from the predecessor's last message on.

        Only samples the cache received before this recorder subscribed: later ones come
        live. One that was on its way right then may be written twice (milliseconds)."""
        parts = run_files(self.options.output)
        index = parts.index(self.output) if self.output in parts else 0
        root = self._root()
        if index == 0 or root is None:
            return []
        # The newest part before this one that holds a message (one killed before its first
        # flush holds none).
        since_ns = next(
            (t for p in reversed(parts[:index]) if (t := last_log_time_ns(p)) is not None), None
        )
        if since_ns is None:
            return []
        try:
            entries = [
                e
                for e in catch_up(self._session, root, since_ns)
                if e.log_time_ns < subscribed_ns and not self._is_excluded(e.key)
            ]
        except zenoh.ZError as exc:
            log.warning("could not catch up from the cache: %s", exc)
            entries = []
        self.caught_up_s = (subscribed_ns - since_ns) / 1e9
        log.info(
            "caught up %d samples from the cache: the %.2f s since the last message of %s",
            len(entries),
            self.caught_up_s,
            ", ".join(str(p) for p in parts[:index]),
        )
        return entries

    def _fetch_early(self) -> None:
        """Off the writer's thread (each query may wait seconds): the current state, then
        the catch-up; the writer writes them when they are here."""
        state: list[zenoh.Sample] = []
        entries: list[CachedSample] = []
        try:
            state = self._current_state()
            entries = self._fetch_catch_up(self._subscribed_ns)
        except Exception:  # the writer waits for this: it must always end
            log.exception("could not fetch the current state or the catch-up")
        finally:
            self._early = (state, entries)

    def _write_early(self) -> None:
        early, self._early = self._early, None
        if early is None:
            return
        state, entries = early
        self._early_done = True
        for sample in state:
            self._write_sample(sample)
        for entry in entries:
            if entry.delete:
                self._log.write_delete(
                    entry.key, entry.encoding, entry.log_time_ns, entry.publish_time_ns
                )
            else:
                channel = self._log.register_channel(entry.key, entry.encoding, KIND_PUT)
                self._log.write(channel, entry.payload, entry.log_time_ns, entry.publish_time_ns)
            self.caught_up += 1

    def _current_state(self) -> list[zenoh.Sample]:
        """The latest value of every state queryable, written once near the start.

        State is put on change only, so a recorder that starts after it was put (a restart
        into ``NAME.1.mcap``, or a slow start under ``moirs up``) would otherwise hold joint
        states with no model or sequence to read them by.
        """
        root = self._root()
        if root is None:
            return []
        out: list[zenoh.Sample] = []
        for suffix in _STATE_QUERIES:
            try:
                replies = list(self._session.get(f"{root}/{suffix}", timeout=_STATE_TIMEOUT_S))
            except zenoh.ZError as exc:
                log.warning("could not ask for %s/%s: %s", root, suffix, exc)
                continue
            out.extend(reply.ok for reply in replies if reply.ok is not None)
        return out

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join()
        for sub in (self._samples, self._tokens):
            if sub is not None:
                sub.undeclare()
        self._log.close()

    def __enter__(self) -> Recorder:
        return self.start()

    def __exit__(self, *_exc: object) -> None:
        self.stop()

    def _is_excluded(self, key: str) -> bool:
        excluded = self._excluded.get(key)
        if excluded is None:
            excluded = any(fnmatch.fnmatchcase(key, p) for p in self.options.exclude)
            self._excluded[key] = excluded
        return excluded

    def _write_sample(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        if self._is_excluded(key):
            return
        log_time_ns = time.time_ns()
        stamp = sample.timestamp
        publish_time_ns = stamp.get_time_as_ntp64().as_nanos() if stamp else log_time_ns
        if sample.kind != zenoh.SampleKind.PUT:
            self._log.write_delete(key, str(sample.encoding), log_time_ns, publish_time_ns)
            return
        channel_id = self._log.register_channel(key, str(sample.encoding), KIND_PUT)
        data = sample.payload.to_bytes()
        self._log.write(channel_id, data, log_time_ns, publish_time_ns)
        if stamp is not None:
            self.lag_s = (log_time_ns - publish_time_ns) / 1e9
        if self.foxglove is not None:  # issue 15
            self.foxglove.on_sample(self._log, key, data, log_time_ns)

    def _drain(self, limit: int) -> int:
        assert self._samples is not None and self._tokens is not None
        count = 0
        while (token := self._tokens.try_recv()) is not None:
            alive = token.kind == zenoh.SampleKind.PUT
            self._log.write_liveliness(str(token.key_expr), alive, time.time_ns())
            count += 1
        while count < limit and (sample := self._samples.try_recv()) is not None:
            self._write_sample(sample)
            count += 1
        return count

    def _run(self) -> None:
        next_flush = time.monotonic() + self.options.flush_interval_s
        try:
            self._log.flush()  # the header: a file killed at once is still an MCAP file
            while not self._stop.is_set() or not self._early_done:
                self._write_early()
                written = self._drain(_BATCH)
                now = time.monotonic()
                if now >= next_flush:
                    self._log.flush()
                    next_flush = now + self.options.flush_interval_s
                if not written:
                    time.sleep(_IDLE_SLEEP_S)
            while self._drain(_BATCH):
                pass
        except BaseException as exc:  # a dead writer must be visible, not a silent hang
            self.error = exc
            log.exception("recorder writer failed")
            raise


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "-o",
        "--output",
        metavar="FILE",
        help="MCAP file to write (default: moirs-ROBOT-YYYYmmdd-HHMMSS.mcap); never "
        "overwritten: if NAME.mcap exists, NAME.1.mcap (then .2 ...) is written instead",
    )
    parser.add_argument(
        "--all-robots", action="store_true", help="record moirs/** rather than moirs/ROBOT/**"
    )
    parser.add_argument(
        "--include-can",
        action="store_true",
        help="also record the CAN-over-Zenoh channel moirs/ROBOT/can "
        "(excluded by default: it is the busiest and least useful)",
    )
    parser.add_argument(
        "--flush-interval",
        type=number("flush interval", "s", minimum=0, exclusive_minimum=True),
        default=0.5,
        metavar="S",
        help="end the MCAP chunk at least this often, bounding what a crash loses (default: 0.5 s)",
    )
    parser.add_argument(
        "--no-foxglove",
        action="store_true",
        help="do not add Foxglove transforms and scenes of the arm (added by default)",
    )
    parser.add_argument(
        "--recover",
        nargs=2,
        metavar=("IN", "OUT"),
        help="do not record: turn a truncated recording IN into a valid, indexed OUT "
        "(a new file: an existing OUT is refused unless --force)",
    )
    parser.add_argument(
        "--force",
        action="store_true",
        help="with --recover: replace an existing OUT (never IN itself, nor a link to it)",
    )


def options_from_args(args: argparse.Namespace) -> RecorderOptions:
    return RecorderOptions(
        output=args.output or default_output(args.robot),
        key_expr=keys.all_robots() if args.all_robots else keys.robot_all(args.robot),
        exclude=() if args.include_can else RecorderOptions.exclude,
        flush_interval_s=args.flush_interval,
        foxglove=not args.no_foxglove,
    )


def _log_earlier_parts(name: str, current: object) -> None:
    """After a restart, every part so far, so that ``docker compose logs`` lists the run."""
    earlier = [p for p in run_files(name) if p != current]
    for path in earlier:
        state = "complete" if is_complete(path) else "cut off: `moirs record --recover` it"
        log.info("earlier part of this recording: %s (%s)", path, state)


def _figures(recorder: Recorder) -> dict[str, object]:
    return {
        "lag_s": round(recorder.lag_s, 3),
        "messages": recorder.message_count,
        "caught_up": recorder.caught_up,
        "caught_up_s": round(recorder.caught_up_s, 3),
    }


def main(conf: zenoh.Config, args: argparse.Namespace) -> None:
    options = options_from_args(args)
    with (
        zenoh.open(conf) as session,
        Recorder(session, options) as recorder,
        Service(session, args.robot, SERVICE_NAME) as service,
    ):
        log.info("recording %s to %s", options.key_expr, recorder.output)
        _log_earlier_parts(options.output, recorder.output)
        status = StatusReporter(service)
        status.report("ready", None, f"recording to {recorder.output}", **_figures(recorder))
        while not service.wait(1.0):
            if recorder.error is not None:
                status.report("fault", None, f"writer failed: {recorder.error}")
                break
            status.refresh(**_figures(recorder))
    log.info("wrote %d messages to %s", recorder.message_count, recorder.output)
