"""Waits that end on what the system says, never on a fixed sleep."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Any

import zenoh

__all__ = ["SampleLog", "wait_sample", "wait_until"]

#: how often a predicate is polled; the wait ends as soon as it holds
POLL_S = 0.01


def wait_until(
    predicate: Callable[[], Any],
    timeout_s: float = 30.0,
    what: str | Callable[[], str] = "the condition",
) -> Any:
    """Poll ``predicate`` until it returns something true, and return that.

    On time-out, ``TimeoutError`` names ``what`` (a callable is called then, so the message
    shows the state at the end of the wait, not at its start).
    """
    deadline = time.monotonic() + timeout_s
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > deadline:
            described = what() if callable(what) else what
            raise TimeoutError(f"timed out after {timeout_s:g} s waiting for {described}")
        time.sleep(POLL_S)


class SampleLog:
    """Every sample put on ``key_expr`` since it was made (a Zenoh subscriber), with waits."""

    def __init__(self, session: zenoh.Session, key_expr: str) -> None:
        self.key_expr = key_expr
        self.samples: list[zenoh.Sample] = []
        self._lock = threading.Lock()
        self._subscriber = session.declare_subscriber(key_expr, self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        with self._lock:
            self.samples.append(sample)

    def payloads(self) -> list[bytes]:
        with self._lock:
            return [bytes(s.payload.to_bytes()) for s in self.samples]

    def wait(
        self, predicate: Callable[[bytes], bool] = lambda _: True, timeout_s: float = 30.0
    ) -> bytes:
        """The first payload (in arrival order) for which ``predicate`` holds."""

        def found() -> bytes | None:
            return next((p for p in self.payloads() if predicate(p)), None)

        return wait_until(
            found, timeout_s, lambda: f"a sample on {self.key_expr}; got {len(self.samples)}"
        )

    def close(self) -> None:
        self._subscriber.undeclare()

    def __enter__(self) -> SampleLog:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()


def wait_sample(
    session: zenoh.Session,
    key_expr: str,
    predicate: Callable[[bytes], bool] = lambda _: True,
    timeout_s: float = 30.0,
    then: Callable[[], object] | None = None,
) -> bytes:
    """Subscribe to ``key_expr``, run ``then()`` (the action that should cause the sample),
    and return the first payload for which ``predicate`` holds."""
    with SampleLog(session, key_expr) as log:
        if then is not None:
            then()
        return log.wait(predicate, timeout_s)
