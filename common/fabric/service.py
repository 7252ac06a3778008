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
of those the line stands for (:class:`RejectionLog`). :class:`LatestValues` is the "put on change,
queryable for the latest" idiom of discovery, modelgen and the scene.
"""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import threading
import time
from collections.abc import Callable, Mapping
from types import FrameType, TracebackType
from typing import Any, TypeVar

import zenoh

from common.fabric import keys
from common.fabric.exceptions import MessageError, MoirsError
from common.fabric.messages import JSON_ENCODING, Ack, ErrorReply, Message
from common.fabric.ordering import in_order
from common.fabric.rejections import RejectionLog
from common.fabric.session import RouterUnreachable, open_client, server_of, service_cli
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

M = TypeVar("M", bound=Message)
#: what a service sends: a message (JSON), or raw ``(payload, encoding)``, e.g. URDF as
#: ``(xml_text, "application/xml")``
Outgoing = Message | tuple[bytes | str, str]


class ReplyError(MoirsError):
    """A queryable answered with an :class:`ErrorReply`, or nobody answered."""

    def __init__(self, kind: str, message: str) -> None:
        super().__init__(f"{kind}: {message}")
        self.kind = kind
        self.message = message


class NoAnswerError(ReplyError):
    """Nobody answered a query in time (kind ``timeout``); ``moirs`` exits with status 1."""

    exit_status = 1

    def __init__(self, message: str) -> None:
        super().__init__("timeout", message)

    def __str__(self) -> str:
        return self.message


def encode_payload(payload: Outgoing) -> tuple[bytes, str]:
    """``(bytes, encoding)`` of an outgoing payload."""
    if isinstance(payload, Message):
        return payload.to_json(), JSON_ENCODING
    data, encoding = payload
    return (data.encode() if isinstance(data, str) else bytes(data)), encoding


#: key suffixes (after ``moirs/{robot}/``) of the command keys: a put of one of them blocks
#: rather than being dropped when a link is congested, and each also answers a query
COMMAND_SUFFIXES = frozenset({"bus/trajectory", "bus/stop", "sim/plug", "sim/unplug", "scene"})


def _is_command(key: str) -> bool:
    parts = keys.split(key)
    return parts is not None and parts[1] in COMMAND_SUFFIXES


def put(session: zenoh.Session, key: str, payload: Outgoing, **options: Any) -> None:
    """Put ``payload`` on ``key`` with its encoding (``options`` go to ``Session.put``).

    Command keys are put with blocking congestion control: Zenoh's default drops a sample
    for a congested link, which would turn a trajectory or a stop into a best-effort one.
    They carry the time they were sent (a Zenoh timestamp), which orders them at their owner;
    a stop goes at real-time priority, past trajectories still in the queues.
    """
    data, encoding = encode_payload(payload)
    if _is_command(key):
        options.setdefault("congestion_control", zenoh.CongestionControl.BLOCK)
        # Stamped when sent: the owner applies a client's commands in the order it sent them
        # (common/fabric/ordering.py), whatever the path or priority each took
        options.setdefault("timestamp", session.new_timestamp())
        if key.endswith("/bus/stop"):
            # ahead of any trajectory still on its way: the stamp keeps it after them
            options.setdefault("priority", zenoh.Priority.REAL_TIME)
            options.setdefault("express", True)
    session.put(key, data, encoding=zenoh.Encoding(encoding), **options)


def wait_answering(session: zenoh.Session, key: str, *, timeout_s: float = 5.0) -> bool:
    """Wait until some queryable matches ``key``, as the router sees it; False on timeout:
    :func:`wait_subscribed` for queries (a query sent before the declaration of its
    queryable reached the router gets no answer at all)."""
    querier = session.declare_querier(key)
    try:
        deadline = time.monotonic() + timeout_s
        while not getattr(querier.matching_status, "matching", False):
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.01)
        return True
    finally:
        querier.undeclare()


def wait_subscribed(session: zenoh.Session, key: str, *, timeout_s: float = 5.0) -> bool:
    """Wait until some subscriber matches ``key``, as the router sees it; False on timeout.

    A put reaches only the subscribers the router knows of: a service that has just come up
    may have declared its subscriber without the declaration having reached the router yet
    (its liveliness token is no proof). A client that must not lose a put waits here, or
    sends the command as a query (:func:`command`), whose answer proves it arrived.
    """
    publisher = session.declare_publisher(key)
    try:
        deadline = time.monotonic() + timeout_s
        # a MatchingStatus object at run time (zenoh's stubs say bool)
        while not getattr(publisher.matching_status, "matching", False):
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.01)
        return True
    finally:
        publisher.undeclare()


def command(session: zenoh.Session, key: str, message: Message, *, timeout_s: float = 2.0) -> Ack:
    """Send a command as a query and return its owner's :class:`Ack`.

    The put form of a command says nothing back; the query form tells accepted from refused,
    and no reply at all means nobody is listening (:class:`NoAnswerError`). A refused command
    is returned, not raised: look at ``ack.accepted``. A bad payload raises
    :class:`ReplyError` of kind ``bad_request``.
    """
    return request(session, key, Ack, message, timeout_s=timeout_s)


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


def request(
    session: zenoh.Session,
    key: str,
    reply_type: type[M],
    payload: Outgoing | None = None,
    *,
    timeout_s: float = 2.0,
) -> M:
    """Query ``key`` and decode the first reply as ``reply_type``.

    Raises :class:`ReplyError` with the error reply's kind, or :class:`NoAnswerError` (kind
    ``timeout``, naming the service that should answer) when no queryable answered;
    :class:`MessageError` when the reply does not match its schema.
    """
    options: dict[str, Any] = {"timeout": timeout_s}
    if payload is not None:
        data, encoding = encode_payload(payload)
        options.update(payload=data, encoding=zenoh.Encoding(encoding))
    for reply in session.get(key, **options):
        if reply.ok is not None:
            return reply_type.from_json(reply.ok.payload.to_bytes())
        if reply.err is not None:
            try:
                err = ErrorReply.from_json(reply.err.payload.to_bytes())
            except MessageError:  # Zenoh's own "Timeout": the queryable did not finish in time
                break
            raise ReplyError(err.kind, err.message)
    who = server_of(key)
    raise NoAnswerError(
        f"no {who} answered on {key} within {timeout_s:g} s: is the {who} running? "
        "(`moirs up` starts it)"
    )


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
