"""The newest sample on a key, kept by Zenoh and decoded only when someone asks.

A service that needs a stream's current value now and then (the planner's default start is
the last joint state, streamed at the bus's 100-250 Hz) should not pay for every sample: a
Python callback per sample costs a GIL hand-over and a thread wake-up each, 3-7 % of a core
at 250 Hz for a value read once per plan. :class:`Latest` declares the subscriber with Zenoh's
``RingChannel(1)``: the Rust side keeps only the newest sample, no Python runs per sample, and
:meth:`Latest.get` decodes it when called.
"""

from __future__ import annotations

import logging
import threading
from typing import Generic, TypeVar

import zenoh

from common.fabric.exceptions import MessageError
from common.fabric.messages import Message

__all__ = ["Latest"]

log = logging.getLogger(__name__)

M = TypeVar("M", bound=Message)


class Latest(Generic[M]):
    """The last valid ``message_type`` put on ``key`` (``None`` before the first).

    A bad payload is logged and skipped: :meth:`get` keeps answering with the last good
    message, and the next good sample replaces it. A delete is ignored. Call
    :meth:`undeclare` (or let the session close) to stop receiving.
    """

    def __init__(self, session: zenoh.Session, key: str, message_type: type[M]) -> None:
        self.key = key
        self.message_type = message_type
        self.rejected = 0
        self._last: M | None = None
        self._lock = threading.Lock()  # try_recv and the decode, one caller at a time
        self._subscriber = session.declare_subscriber(key, zenoh.handlers.RingChannel(1))

    def get(self) -> M | None:
        """The newest valid message on the key so far, decoded now if it is new."""
        with self._lock:
            sample = self._subscriber.try_recv()
            if sample is not None and sample.kind == zenoh.SampleKind.PUT:
                try:
                    self.message_type.check_size(len(sample.payload))
                    self._last = self.message_type.from_json(sample.payload.to_bytes())
                except MessageError as exc:
                    self.rejected += 1
                    log.warning("rejected a sample on %s (keeping the last good one): %s",
                                self.key, exc)  # fmt: skip
            return self._last

    def undeclare(self) -> None:
        self._subscriber.undeclare()
