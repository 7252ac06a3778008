"""State put on change, sent so that no queue drops it: one thread per service, in order.

A state key (discovery's sequence, modelgen's ``model/*``, every ``status/*``) is put once,
when the state changes. Zenoh's default congestion control drops a sample that meets a full
queue, and then that change is lost to every live subscriber until the next one: a 30-minute
chaos run (2 spinning processes, load 4-6) saw modelgen's ``model/info`` and ``ready`` of a
new arm reach the recorder but neither the planner nor a client, and the planner stayed on the
previous arm for 50 s. Blocking congestion control never drops, but a blocking put inside a
Zenoh callback stalls the session's receive path (``tests/security/test_fuzz.py``), and
statuses are said from callbacks too. So each :class:`~common.fabric.service.Service` has one
:class:`StateSender`: callers enqueue and return at once; its thread puts (and deletes) in
the order they were enqueued, with ``CongestionControl.BLOCK``.
"""

from __future__ import annotations

import collections
import contextlib
import threading
from typing import Any

import zenoh

__all__ = ["StateSender"]


class StateSender:
    """Puts and deletes of state keys, in order, with blocking congestion control."""

    #: how long :meth:`close` waits for what is still queued (a last status, say)
    CLOSE_TIMEOUT_S = 2.0

    def __init__(self, session: zenoh.Session, name: str) -> None:
        self._session = session
        self._queue: collections.deque[tuple[str, bytes | None, dict[str, Any]]] = (
            collections.deque()
        )
        self._cond = threading.Condition()
        self._closed = False
        self._idle = True
        self._thread = threading.Thread(target=self._run, name=f"{name}-state", daemon=True)
        self._thread.start()

    def put(self, key: str, payload: bytes, **options: Any) -> None:
        """Queue a put of ``payload`` on ``key`` (``options``: ``encoding``, ``priority``...)."""
        self._enqueue(key, payload, options)

    def delete(self, key: str) -> None:
        """Queue a delete of ``key``, after every put queued before it."""
        self._enqueue(key, None, {})

    def flush(self, timeout_s: float) -> bool:
        """Wait until everything queued so far is sent; False on timeout."""
        with self._cond:
            return self._cond.wait_for(lambda: self._idle and not self._queue, timeout_s)

    def close(self) -> None:
        """Send what is queued (up to :attr:`CLOSE_TIMEOUT_S`), then stop the thread."""
        self.flush(self.CLOSE_TIMEOUT_S)
        with self._cond:
            self._closed = True
            self._cond.notify_all()
        self._thread.join(self.CLOSE_TIMEOUT_S)

    def _enqueue(self, key: str, payload: bytes | None, options: dict[str, Any]) -> None:
        with self._cond:
            if self._closed:
                return  # the service is gone: nobody is to hear of its state
            self._queue.append((key, payload, options))
            self._cond.notify_all()

    def _run(self) -> None:
        while True:
            with self._cond:
                self._idle = True
                self._cond.notify_all()
                self._cond.wait_for(lambda: self._closed or bool(self._queue))
                if not self._queue:
                    return  # closed, and nothing left
                key, payload, options = self._queue.popleft()
                self._idle = False
            # a closed session (the service's end) cannot send: nothing to do about it then
            with contextlib.suppress(zenoh.ZError):
                if payload is None:
                    self._session.delete(key, congestion_control=zenoh.CongestionControl.BLOCK)
                else:
                    self._session.put(
                        key, payload, congestion_control=zenoh.CongestionControl.BLOCK, **options
                    )
