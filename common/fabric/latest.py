"""The latest values on keys: the newest sample received (:class:`Latest`), and the values
a service puts on change and answers queries with (:class:`LatestValues`).

A service that needs a stream's current value now and then (the planner's default start is
the last joint state, streamed at the bus's 100-250 Hz) should not pay for every sample: a
Python callback per sample costs a GIL hand-over and a thread wake-up each, 3-7 % of a core
at 250 Hz for a value read once per plan. :class:`Latest` declares the subscriber with Zenoh's
``RingChannel(1)``: the Rust side keeps only the newest sample, no Python runs per sample, and
:meth:`Latest.get` decodes it when called.

:class:`LatestValues` is the "put on change, queryable for the latest" idiom of discovery,
modelgen, the scene and the bus's status (``Service.latest`` makes one).
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any, Generic, TypeVar

import zenoh

from common.fabric.exceptions import MessageError
from common.fabric.messages import JSON_ENCODING, ErrorReply, Message
from common.fabric.session import Outgoing, encode_payload

if TYPE_CHECKING:
    from common.fabric.service import Service

__all__ = ["Latest", "LatestValues"]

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


class LatestValues:
    """Put on change, and answer queries with the latest values, for one or more keys.

    :meth:`publish` replaces several keys in one step: a query on ``query_key`` (say
    ``moirs/arm/model/*``) is answered from one snapshot, so a client that gets the URDF and
    the info in one query never sees two models mixed. Before the first publish, queries get
    an ``ErrorReply`` of ``empty_kind``.
    """

    def __init__(
        self,
        service: Service,
        query_key: str,
        *,
        empty_kind: str = "no_model",
        empty_message: str = "nothing published yet",
        priority: zenoh.Priority | None = None,
    ) -> None:
        self._service = service
        #: put options: a ``priority`` above the data's lets a state overtake a flood of data
        #: (the bus's status during a flood of trajectories), and goes out unbatched, put
        #: by the caller at once; without one, values go through the service's
        #: :class:`~common.fabric.state_sender.StateSender`, which never drops them
        self.put_options: dict[str, Any] = (
            {} if priority is None else {"priority": priority, "express": True}
        )
        self._direct = priority is not None
        self._query_key = zenoh.KeyExpr(query_key)
        self._empty = ErrorReply(empty_kind, empty_message)
        self._lock = threading.Lock()
        self._snapshot: dict[str, tuple[bytes, str]] = {}
        service.track(
            service.session.declare_queryable(
                query_key, service.guard(f"query on {query_key}", self._on_query)
            )
        )

    def publish(self, values: Mapping[str, Outgoing]) -> list[str]:
        """Replace the values of ``values``' keys at once; put those that changed.

        Returns the keys that were put. Every key must lie within ``query_key``.
        """
        encoded = {key: encode_payload(value) for key, value in values.items()}
        for key in encoded:
            if not self._query_key.includes(key):
                raise ValueError(f"key {key!r} is outside {str(self._query_key)!r}")
        with self._lock:
            changed = [key for key, value in encoded.items() if self._snapshot.get(key) != value]
            self._snapshot = {**self._snapshot, **encoded}
            # Puts happen under the lock, so that two publishes cannot interleave their puts.
            for key in changed:
                data, encoding = encoded[key]
                if self._direct:
                    # Not blocking congestion control: these puts also run inside Zenoh
                    # callbacks, where blocking stalled a flooded service's receive path
                    # (tests/security/test_fuzz.py); a late subscriber queries for the latest.
                    self._service.session.put(
                        key, data, encoding=zenoh.Encoding(encoding), **self.put_options
                    )
                else:
                    self._service.states.put(key, data, encoding=zenoh.Encoding(encoding))
        return changed

    def clear(self) -> list[str]:
        """Forget every value and delete its key, so subscribers see the model go away.

        Returns the keys that were deleted; queries get the ``empty_kind`` error again.
        """
        with self._lock:
            gone = list(self._snapshot)
            self._snapshot = {}
            for key in gone:
                if self._direct:
                    self._service.session.delete(key)
                else:
                    self._service.states.delete(key)
        return gone

    def get(self, key: str) -> tuple[bytes, str] | None:
        with self._lock:
            return self._snapshot.get(key)

    def _on_query(self, query: zenoh.Query) -> None:
        with self._lock:
            snapshot = self._snapshot
        matching = [(k, v) for k, v in snapshot.items() if query.key_expr.intersects(k)]
        if not matching:
            query.reply_err(self._empty.to_json(), encoding=JSON_ENCODING)
            return
        for key, (data, encoding) in matching:
            query.reply(key, data, encoding=zenoh.Encoding(encoding))
