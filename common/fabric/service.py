"""One shape for every moirs service.

A service is a module with ``main(conf: zenoh.Config, args) -> None``::

    def main(conf: zenoh.Config, args: argparse.Namespace) -> None:
        with zenoh.open(conf) as session, Service(session, args.robot, "modelgen") as svc:
            svc.subscribe(keys.discovery_sequence(args.robot), on_sequence, Sequence)
            svc.wait()

and a three-line ``cli.py``::

    from common.fabric.service import service_cli
    from services.modelgen import service
    add_arguments, run = service_cli(service.main, service.add_arguments)

:class:`Service` declares the liveliness token ``moirs/{robot}/alive/{name}``, turns SIGINT
and SIGTERM into a clean stop, and wraps every callback so that an exception or a bad payload
is logged as a rejection (or answered with an :class:`~common.fabric.messages.ErrorReply`) and the
service goes on. A flood costs little: a payload over its message type's ``MAX_BYTES`` is dropped
before it is decoded, and rejections are logged at most once per key per second, with the count
of those the line stands for (:class:`RejectionLog`). :meth:`Service.latest` makes a
:class:`~common.fabric.latest.LatestValues`, the "put on change, queryable for the latest"
idiom. The client's calls (:func:`put`, :func:`request`, :func:`command`, ...) live in
:mod:`common.fabric.session` and are re-exported here.
"""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import threading
import time
from collections.abc import Callable
from types import FrameType, TracebackType
from typing import Any

import zenoh

from common.fabric import keys
from common.fabric.exceptions import MessageError, MoirsError
from common.fabric.latest import LatestValues
from common.fabric.messages import JSON_ENCODING, Ack, ErrorReply, Message
from common.fabric.ordering import in_order
from common.fabric.rejections import RejectionLog
from common.fabric.session import (
    COMMAND_SUFFIXES,
    NoAnswerError,
    Outgoing,
    ReplyError,
    RouterUnreachable,
    command,
    encode_payload,
    open_client,
    put,
    request,
    service_cli,
    wait_answering,
    wait_subscribed,
)
from common.fabric.state_sender import StateSender

__all__ = [
    "COMMAND_SUFFIXES",
    "LatestValues",
    "NoAnswerError",
    "Outgoing",
    "RejectionLog",
    "ReplyError",
    "RouterUnreachable",
    "Service",
    "acknowledge",
    "command",
    "encode_payload",
    "open_client",
    "put",
    "request",
    "service_cli",
    "wait_answering",
    "wait_subscribed",
]

log = logging.getLogger("moirs.service")


def acknowledge(handler: Callable[[Any], Ack], message: Message) -> Ack:
    """``handler(message)``, with a :class:`MoirsError` it raises as a refusal naming it.

    A :class:`MessageError` (a bad payload) is raised on: it is a ``bad_request``, not a
    refusal of a well-formed command.
    """
    try:
        return handler(message)
    except MessageError:
        raise
    except MoirsError as exc:
        return Ack("refused", str(exc))


def _error_for(exc: BaseException) -> ErrorReply:
    if isinstance(exc, MessageError):
        return ErrorReply("bad_request", str(exc))
    kind = getattr(exc, "kind", None)
    if isinstance(kind, str) and kind in ErrorReply.KINDS:
        return ErrorReply(kind, str(exc))
    return ErrorReply("internal", f"{type(exc).__name__}: {exc}")


#: set by ``moirs up`` in each child's environment: the supervisor's pid
SUPERVISOR_ENV = "MOIRS_SUPERVISOR_PID"


def _supervisor() -> str | None:
    """The pid of the ``moirs up`` that started this process itself, if one did (not a
    grandchild: the environment is inherited)."""
    supervisor = os.environ.get(SUPERVISOR_ENV)
    return supervisor if supervisor == str(os.getppid()) else None


def _exit_soon(log: logging.Logger, name: str) -> None:
    """Exit the process after :attr:`Service.ORPHAN_EXIT_S` if it has not exited by then."""

    def force() -> None:
        time.sleep(Service.ORPHAN_EXIT_S)
        log.warning("%s: clean stop took over %.0f s without a supervisor; exiting", name,
                    Service.ORPHAN_EXIT_S)  # fmt: skip
        os._exit(1)

    threading.Thread(target=force, name="orphan-exit", daemon=True).start()


class Service:
    """A running service: its liveliness token, its stop event and its guarded callbacks.

    Use it as a context manager inside ``with zenoh.open(conf) as session``. Entities
    declared through it are undeclared when it exits, before the session closes.
    ``rejected`` counts payloads and callbacks that failed (tests and status use it);
    ``failed`` those of them that failed by a bug (an exception that is no
    :class:`MoirsError`, which moirs raises on purpose, and carries no error ``kind``).
    """

    def __init__(
        self, session: zenoh.Session, robot: str, name: str, *, handle_signals: bool = True
    ) -> None:
        self.session = session
        self.robot = keys.validate_robot(robot)
        self.name = keys.validate_chunk(name, "service name")
        self.log = logging.getLogger(f"moirs.{name}")
        self.stop_event = threading.Event()
        self.rejected = 0
        self.failed = 0
        self.rejections = RejectionLog(self.log)
        self._handle_signals = handle_signals
        self._entities: list[Any] = []
        self._previous_handlers: dict[int, Any] = {}
        self._token: zenoh.LivelinessToken | None = None
        self._lock = threading.Lock()
        self._supervisor = _supervisor()
        self._signalled = False
        #: state keys (statuses, models, the sequence) go out through it: never dropped
        self.states = StateSender(session, name)

    # -- lifetime ---------------------------------------------------------------------------
    def __enter__(self) -> Service:
        if self._handle_signals and threading.current_thread() is threading.main_thread():
            for signum in (signal.SIGINT, signal.SIGTERM):
                self._previous_handlers[signum] = signal.signal(signum, self._on_signal)
        self._token = self.session.liveliness().declare_token(keys.alive(self.robot, self.name))
        self.log.info("%s up on %s", self.name, keys.prefix(self.robot))
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.stop_event.set()
        self.states.close()  # the last statuses first, while the session still carries them
        for entity in reversed(self._entities):
            with contextlib.suppress(zenoh.ZError):  # already gone with a closed session
                entity.undeclare()
        self._entities.clear()
        self.rejections.flush()
        if self._token is not None:
            self._token.undeclare()
            self._token = None
        for signum, handler in self._previous_handlers.items():
            signal.signal(signum, handler)
        self._previous_handlers.clear()

    def _on_signal(self, signum: int, _frame: FrameType | None) -> None:
        # A handler runs between two bytecodes of the main thread, and a second signal can
        # interrupt the first handler inside Event.set, whose lock is not reentrant: the
        # nested set then waits for that lock forever (a simulator hung so in CI after its
        # supervisor was killed). Only the first signal does anything.
        if self._signalled:
            return
        self._signalled = True
        self.log.info("%s stopping on %s", self.name, signal.Signals(signum).name)
        self.stop_event.set()
        if self._orphaned():
            _exit_soon(self.log, self.name)

    #: a supervised service whose supervisor is gone stops, and exits after this long even if
    #: its clean stop hangs (its Zenoh router, the supervisor, is gone with it)
    ORPHAN_EXIT_S = 5.0

    def _orphaned(self) -> bool:
        return self._supervisor is not None and self._supervisor != str(os.getppid())

    def stop(self) -> None:
        self.stop_event.set()

    def wait(self, timeout_s: float | None = None) -> bool:
        """Block until :meth:`stop` or a signal; True if stopped, False on timeout."""
        # Event.wait in short slices, so that the main thread still runs signal handlers.
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while not self.stop_event.wait(0.2):
            if self._orphaned():  # the supervisor died and its death signal did not reach us
                self.log.warning("%s: its supervisor is gone; stopping", self.name)
                self.stop_event.set()
                _exit_soon(self.log, self.name)
                break
            if deadline is not None and time.monotonic() >= deadline:
                return False
        return True

    def track(self, entity: Any) -> Any:
        """Undeclare ``entity`` when the service exits; returns it."""
        self._entities.append(entity)
        return entity

    # -- guarded callbacks ------------------------------------------------------------------
    def _reject(self, what: str, exc: BaseException) -> None:
        # Counted always, logged at most once a second per ``what`` (a declared key), so that
        # a flood costs a counter, not a log line, each.
        with self._lock:
            self.rejected += 1
        if isinstance(exc, MoirsError) and not isinstance(getattr(exc, "kind", None), str):
            # a bad payload or value, said with the value: a rejection, not a bug
            self.rejections.report(what, logging.WARNING, f"rejected {what}: {exc}")
        elif isinstance(getattr(exc, "kind", None), str):
            # An error with a kind (unreachable, timeout, ...) is an answer, not a bug.
            kind = exc.kind  # type: ignore[attr-defined]
            self.rejections.report(what, logging.WARNING, f"{what}: {kind}: {exc}")
        else:
            with self._lock:
                self.failed += 1
            text = f"{what} failed: {type(exc).__name__}: {exc}"
            self.rejections.report(what, logging.ERROR, text, exc_info=exc)

    def guard(self, what: str, callback: Callable[[Any], None]) -> Callable[[Any], None]:
        """``callback`` wrapped so that any exception is logged as a rejection, not raised."""

        def guarded(arg: Any) -> None:
            try:
                callback(arg)
            except Exception as exc:
                self._reject(what, exc)

        return guarded

    def subscribe(
        self,
        key: str,
        callback: Callable[..., None],
        message_type: type[Message] | None = None,
        *,
        ordered: bool = False,
    ) -> zenoh.Subscriber[None]:
        """Subscribe ``callback(sample)``, or ``callback(message, sample)`` with a type.

        With ``message_type`` the payload is validated first, and a bad one is rejected
        (logged, counted) without calling ``callback``; one over ``message_type.MAX_BYTES``
        is not even copied out of Zenoh. ``ordered``: run on Zenoh's receiving thread, in
        arrival order with the session's other ordered callbacks
        (:func:`~common.fabric.ordering.in_order`; for quick callbacks only).
        """
        if message_type is None:
            handler = callback
        else:

            def handler(sample: zenoh.Sample) -> None:
                if sample.kind != zenoh.SampleKind.PUT:
                    return
                message_type.check_size(len(sample.payload))
                callback(message_type.from_json(sample.payload.to_bytes()), sample)

        guarded = self.guard(f"sample on {key}", handler)
        return self.track(
            self.session.declare_subscriber(key, in_order(guarded) if ordered else guarded)
        )

    def serve(
        self,
        key: str,
        handler: Callable[..., Outgoing | None],
        request_type: type[Message] | None = None,
        *,
        complete: bool = True,
        ordered: bool = False,
    ) -> zenoh.Queryable[None]:
        """Answer queries on ``key`` with ``handler(query)``, or ``handler(request, query)``.

        The handler returns what to reply (``None``: no reply). A bad request payload or a
        :class:`MessageError` becomes an ``ErrorReply`` of kind ``bad_request``; an exception
        with a ``kind`` attribute among the error kinds keeps its kind; anything else is
        ``internal``. The service always goes on. ``ordered``: as for :meth:`subscribe`.
        """

        def on_query(query: zenoh.Query) -> None:
            self.answer(query, key, handler, request_type)

        guarded = self.guard(f"query on {key}", on_query)
        return self.track(
            self.session.declare_queryable(
                key, in_order(guarded) if ordered else guarded, complete=complete
            )
        )

    def answer(
        self,
        query: zenoh.Query,
        key: str,
        handler: Callable[..., Outgoing | None],
        request_type: type[Message] | None = None,
    ) -> None:
        """Reply to one ``query`` as :meth:`serve` does; for queries taken from a channel.

        A service that must not run Python on Zenoh's receive path (the simulator's
        commands) declares its queryable with a bounded channel and answers from a worker.
        """
        try:
            if request_type is None:
                result = handler(query)
            else:
                if query.payload is None:
                    raise MessageError(f"a query on {key} needs a {request_type.__name__}")
                request_type.check_size(len(query.payload))
                result = handler(request_type.from_json(query.payload.to_bytes()), query)
            if result is not None:
                try:
                    data, encoding = encode_payload(result)
                except MessageError as exc:  # our reply is wrong, not the request
                    raise RuntimeError(f"reply does not match its schema: {exc}") from None
                query.reply(key, data, encoding=zenoh.Encoding(encoding))
        except Exception as exc:
            self._reject(f"query on {key}", exc)
            query.reply_err(_error_for(exc).to_json(), encoding=JSON_ENCODING)

    def command(
        self,
        key: str,
        handler: Callable[[Any], Ack],
        message_type: type[Message],
        *,
        current: Callable[[], Outgoing] | None = None,
        ordered: bool = False,
    ) -> None:
        """Serve a command key in both forms with one ``handler(message) -> Ack``.

        A put runs the handler and logs a refusal; a query runs it and replies with the
        :class:`Ack`. A :class:`MoirsError` raised by the handler is a refusal naming it; a
        bad payload is an ``ErrorReply`` of kind ``bad_request`` to a query, a logged
        rejection for a put. A key that is also state (``scene``) passes ``current``: a query
        with no payload is answered with ``current()``, the value now in force. ``ordered``:
        both forms in arrival order with the session's other ordered callbacks (a quick
        ``handler`` only; see :meth:`subscribe`).
        """

        def on_put(message: Message, _sample: zenoh.Sample) -> None:
            self.run_put(key, handler, message)

        def on_query(query: zenoh.Query) -> Outgoing:
            if query.payload is None and current is not None:
                return current()
            if query.payload is None:
                raise MessageError(f"a command on {key} needs a {message_type.__name__}")
            message_type.check_size(len(query.payload))
            return acknowledge(handler, message_type.from_json(query.payload.to_bytes()))

        self.subscribe(key, on_put, message_type, ordered=ordered)
        self.serve(key, on_query, ordered=ordered)

    def run_put(self, key: str, handler: Callable[[Any], Ack], message: Message) -> Ack:
        """Run a command that came as a put: there is nobody to answer, so a refusal is logged."""
        ack = acknowledge(handler, message)
        if not ack.accepted:
            self.rejections.report(
                f"command on {key}", logging.WARNING, f"refused {key}: {ack.reason}"
            )
        return ack

    def latest(
        self,
        query_key: str,
        *,
        empty_kind: str = "no_model",
        empty_message: str = "nothing published yet",
        priority: zenoh.Priority | None = None,
    ) -> LatestValues:
        """A :class:`LatestValues` that answers queries on ``query_key``."""
        return LatestValues(
            self, query_key, empty_kind=empty_kind, empty_message=empty_message, priority=priority
        )
