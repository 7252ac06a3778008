"""``moirs replay FILE [--rate R] [--as ROBOT] [--commands]``, saying where in the recording it is.

The replay itself is :func:`services.recorder.replay.replay` (its flags, safety rules and
docs are the recorder's); this command adds what a person at a terminal needs: the position
in the recording (a bar on a terminal, a line every few seconds otherwise: message i of N),
and a Ctrl-C that ends it at once with ``interrupted``, exit 130, rather than after the
current gap between two recorded messages.
"""

from __future__ import annotations

import argparse
import logging
import threading
from pathlib import Path

import zenoh

from common.fabric.service import service_cli
from moirs.progress import Progress
from services.recorder import replay as recorder

__all__ = ["add_arguments", "run"]

log = logging.getLogger("moirs.replay")


def _message_count(path: str) -> int | None:
    """Messages in the recording per its summary; None for a file cut short (no summary)."""
    from mcap.exceptions import McapError
    from mcap.reader import make_reader

    try:
        with Path(path).open("rb") as stream:
            summary = make_reader(stream).get_summary()
    except (McapError, ValueError, EOFError, OSError):
        return None
    if summary is None or summary.statistics is None:
        return None
    return int(summary.statistics.message_count)


class _Position:
    """The replay's ``stop``: it asks before each recorded message, which counts them."""

    def __init__(self, stop: threading.Event, bar: Progress) -> None:
        self._stop, self._bar, self.read = stop, bar, 0

    def is_set(self) -> bool:
        self.read += 1
        self._bar.update(self.read)
        return self._stop.is_set()


def _main(conf: zenoh.Config, args: argparse.Namespace) -> None:
    from common.fabric.service import Service

    if not Path(args.file).is_file():
        raise recorder.ReplayError(f"recording {args.file!r} does not exist")
    rate = 0.0 if args.fast else args.rate
    total = _message_count(args.file)
    with zenoh.open(conf) as session:
        recorder.check_target(session, args.as_robot, i_know=args.i_know)
        # No signal handler of the service's: Ctrl-C raises here, inside a gap's sleep too.
        with (
            Service(session, args.as_robot, "replay", handle_signals=False) as service,
            Progress("moirs replay", "messages", total) as bar,
        ):
            pace = "as fast as possible" if rate == 0 else f"at {rate:g}x"
            bar.line(f"replaying {args.file} ({total or 'unknown'} messages) {pace}")
            stats = recorder.replay(
                session,
                args.file,
                rate=rate,
                topics=args.topics,
                stop=_Position(service.stop_event, bar),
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


add_arguments, run = service_cli(_main, recorder.add_arguments)
