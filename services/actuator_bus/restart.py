"""What a restarted bus knows about the process before it: a marker file while executing.

The bus writes the marker when a trajectory starts and removes it when the bus leaves
``executing``; a bus that starts and finds one was killed mid-trajectory (SIGKILL, a crash)
and says so first: ``aborted: restarted during a trajectory (...)``. The drives of a CiA 402
chain hold their last target by themselves meanwhile.
"""

from __future__ import annotations

import contextlib
import hashlib
import logging
import os
import tempfile
from pathlib import Path

__all__ = ["RestartMarker", "default_state_file"]

log = logging.getLogger("moirs.actuator_bus")


def default_state_file(robot: str, scope: str = "") -> Path:
    """``$XDG_RUNTIME_DIR`` (else the temp dir) ``/moirs-{robot}-{hash}-actuator-bus.executing``;
    ``hash``: of ``scope`` (the Zenoh endpoints), so that two systems on one host with the same
    robot name do not read each other's marker."""
    base = os.environ.get("XDG_RUNTIME_DIR") or tempfile.gettempdir()
    digest = hashlib.sha256(scope.encode()).hexdigest()[:8]
    return Path(base) / f"moirs-{robot}-{digest}-actuator-bus.executing"


class RestartMarker:
    """The marker at ``path``; with None, a no-op (tests that run no process)."""

    def __init__(self, path: Path | None) -> None:
        self.path = path
        self._marked = False

    def take(self) -> str:
        """What the previous process was executing when it died, or ''; removes the marker."""
        if self.path is None or not self.path.exists():
            return ""
        try:
            what = self.path.read_text(encoding="utf-8").strip() or "unknown"
        except OSError as exc:
            what = f"marker unreadable: {exc}"
        self.clear(force=True)
        return what

    def mark(self, what: str) -> None:
        if self.path is None:
            return
        try:
            self.path.write_text(what, encoding="utf-8")
            self._marked = True
        except OSError as exc:  # not worth refusing a trajectory over
            log.warning("cannot write %s: %s", self.path, exc)

    def clear(self, force: bool = False) -> None:
        if self.path is None or not (self._marked or force):
            return
        self._marked = False
        with contextlib.suppress(OSError):
            self.path.unlink()
