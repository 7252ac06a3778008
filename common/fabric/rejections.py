"""Rate-limited rejection logs: a flood of bad payloads costs a counter, not a log line each.

A service logs the first rejection on a key at once, then at most one line per key per
``interval_s``; that line carries how many rejections it stands for since the last one. Lines
are cut to :data:`~common.fabric.validation.MAX_ERROR_CHARS`, so that a 5 MB payload can never
make a 15 MB log line (issue 14: a 10k/s flood grew ``sim.log`` by 14 MB).
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass

from common.fabric.validation import shorten

__all__ = ["RejectionLog"]


@dataclass
class _KeyState:
    logged_at: float  # monotonic s of the last line for this key
    suppressed: int = 0  # rejections since that line, not logged


class RejectionLog:
    """Logs rejections on ``log`` at most once per key per ``interval_s`` seconds."""

    #: keys remembered at most (beyond it, those quiet for ``interval_s`` are forgotten)
    MAX_KEYS = 1024

    def __init__(self, log: logging.Logger, interval_s: float = 1.0) -> None:
        self.log = log
        self.interval_s = interval_s
        self._keys: dict[str, _KeyState] = {}
        self._lock = threading.Lock()

    def report(
        self,
        key: str,
        level: int,
        text: str,
        exc_info: BaseException | None = None,
    ) -> bool:
        """Count a rejection on ``key``; log ``text`` if the key's interval is over.

        Returns True if a line was written. ``key`` should come from a bounded set (the key
        expression a service declared, not a sender's concrete key).
        """
        now = time.monotonic()
        with self._lock:
            state = self._keys.get(key)
            if state is not None and now - state.logged_at < self.interval_s:
                state.suppressed += 1
                return False
            suppressed = state.suppressed if state is not None else 0
            since = now - state.logged_at if state is not None else 0.0
            if state is None and len(self._keys) >= self.MAX_KEYS:
                # A caller's ``what`` may carry a value (modelgen names the sequence): forget
                # the quiet keys rather than grow without bound.
                self._keys = {
                    k: s
                    for k, s in self._keys.items()
                    if s.suppressed or now - s.logged_at < self.interval_s
                }
            self._keys[key] = _KeyState(logged_at=now)
        line = shorten(text)
        if suppressed:
            line += f" (and {suppressed} more rejected on this key in the last {since:.1f} s)"
        self.log.log(level, "%s", line, exc_info=exc_info)
        return True

    def flush(self) -> None:
        """Log the count of every key's rejections not yet logged (at service exit)."""
        with self._lock:
            pending = [(k, s.suppressed) for k, s in self._keys.items() if s.suppressed]
            for key, _ in pending:
                self._keys[key].suppressed = 0
        for key, count in pending:
            self.log.warning("%s: %d more rejected since the last line", key, count)
