"""What a long command says while it works: a bar on a terminal, plain lines otherwise.

Anything that may take more than 2 s says what it is doing (issue 24). On a terminal that is
a tqdm bar on stderr; piped or redirected, it is a plain line when the work starts, at most
one every ``every_s`` while it goes on, and one at the end, so that a log shows progress
without a carriage-return mess::

    with Progress("moirs design", "candidates", total=120) as bar:
        bar.update(64, "best so far H1-L2-L1")

:func:`announce_if_slow` prints one line only if a step outlasts ``after_s`` (a numba
compile, a viewer's start), so that the fast case stays quiet.
"""

from __future__ import annotations

import contextlib
import sys
import threading
import time
from collections.abc import Iterator
from types import TracebackType
from typing import IO, Any

__all__ = ["Progress", "announce_if_slow", "is_terminal"]


def is_terminal(stream: IO[str]) -> bool:
    try:
        return stream.isatty()
    except (AttributeError, ValueError):  # closed, or not a real file
        return False


class Progress:
    """Progress of ``prog``'s work on ``total`` ``unit`` (None: unknown), on ``stream``."""

    def __init__(
        self,
        prog: str,
        unit: str,
        total: float | None = None,
        *,
        stream: IO[str] | None = None,
        every_s: float = 5.0,
        enabled: bool = True,
        terminal: bool | None = None,
    ) -> None:
        self.prog, self.unit, self.total = prog, unit, total
        self.stream = stream if stream is not None else sys.stderr
        self.every_s = every_s
        self.enabled = enabled
        self.done: float = 0
        self.note = ""
        self._last_line = -1e9
        self._bar: Any = None
        if enabled and (is_terminal(self.stream) if terminal is None else terminal):
            from tqdm import tqdm

            self._bar = tqdm(
                total=total, unit=f" {unit}", file=self.stream, leave=False, dynamic_ncols=True
            )
            self._bar.set_description_str(prog, refresh=False)

    def __enter__(self) -> Progress:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def _amount(self) -> str:
        done = f"{self.done:g}" if isinstance(self.done, int) else f"{self.done:.1f}"
        if self.total is None:
            return f"{done} {self.unit}"
        total = f"{self.total:g}" if isinstance(self.total, int) else f"{self.total:.1f}"
        return f"{done} of {total} {self.unit}"

    def update(
        self, done: float, note: str = "", *, total: float | None = None, label: str = ""
    ) -> None:
        """Now ``done`` (absolute, not an increment); ``note`` says what else is known."""
        if not self.enabled:
            return
        self.done, self.note = done, note or self.note
        if total is not None:
            self.total = total
        if self._bar is not None:
            if label:
                self._bar.set_description_str(f"{self.prog}: {label}", refresh=False)
            if total is not None:
                self._bar.total = total
            self._bar.n = done
            self._bar.set_postfix_str(self.note, refresh=False)
            self._bar.refresh()
            return
        now = time.monotonic()
        if now - self._last_line >= self.every_s:
            self._last_line = now
            self.line(f"{label + ': ' if label else ''}{self._amount()}")

    def line(self, text: str) -> None:
        """One plain line (above the bar on a terminal)."""
        if not self.enabled:
            return
        full = f"{self.prog}: {text}{'; ' + self.note if self.note else ''}"
        if self._bar is not None:
            self._bar.write(full, file=self.stream)
        else:
            print(full, file=self.stream, flush=True)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None


@contextlib.contextmanager
def announce_if_slow(
    message: str, after_s: float = 2.0, stream: IO[str] | None = None
) -> Iterator[None]:
    """Print ``message`` once if the block is still running after ``after_s`` seconds."""
    out = stream if stream is not None else sys.stderr
    timer = threading.Timer(after_s, lambda: print(message, file=out, flush=True))
    timer.daemon = True
    timer.start()
    try:
        yield
    finally:
        timer.cancel()
