"""A client's session and its calls: opening it (one clean line when the router is not there),
putting, querying and sending commands.

``zenoh.open`` in client mode raises ``zenoh.ZError: Unable to connect to any of [...]! at
/root/.cargo/...`` when nothing listens (issue 17). :func:`open_client` turns that into
:class:`RouterUnreachable`, which names the endpoint, suggests ``moirs up`` or ``--connect``, and
makes ``moirs`` exit with status 1 (a bad argument stays status 2); :func:`service_cli` (the
``run`` of every service, and of ``view``, ``record`` and ``replay``) does the same.
:func:`server_of` names the service behind a key, for the matching "no planner answered ..."
line of a query timeout.

The calls: :func:`put` (a command key with blocking congestion control, stamped and ordered),
:func:`request` (query and decode, :class:`ReplyError` / :class:`NoAnswerError`), :func:`command`
(a command as a query, answered with an :class:`~common.fabric.messages.Ack`), and
:func:`wait_subscribed` / :func:`wait_answering` for a client that must not lose a put or a
query sent before the router knew of its receiver. :mod:`common.fabric.service` re-exports them.
"""

from __future__ import annotations

import argparse
import logging
import time
from collections.abc import Callable
from typing import Any, TypeVar

import zenoh

from common.fabric import keys
from common.fabric.exceptions import MessageError, MoirsError
from common.fabric.messages import JSON_ENCODING, Ack, ErrorReply, Message
from common.fabric.zenoh_conf import add_zenoh_arguments, get_setting, zenoh_config_from_args

__all__ = [
    "COMMAND_SUFFIXES",
    "NoAnswerError",
    "Outgoing",
    "ReplyError",
    "RouterUnreachable",
    "command",
    "encode_payload",
    "open_client",
    "put",
    "request",
    "server_of",
    "service_cli",
    "wait_answering",
    "wait_subscribed",
    "zenoh_failure",
]

#: key suffix -> the service that answers queries on it (``moirs up`` starts each)
_SERVERS = {
    "planner/plan": "planner",
    "scene": "planner",
    "discovery/sequence": "discovery",
    "bus/status": "actuator-bus",
}


class RouterUnreachable(MoirsError):
    """The Zenoh router could not be reached; ``moirs`` exits with :attr:`exit_status`."""

    exit_status = 1


def server_of(key: str) -> str:
    """The service that answers queries on ``key``, e.g. ``"planner"``; else ``"service"``."""
    parts = keys.split(key)
    if parts is None:
        return "service"
    suffix = parts[1]
    if suffix.startswith("model/"):
        return "modelgen"
    return _SERVERS.get(suffix, "service")


def zenoh_failure(conf: zenoh.Config, exc: zenoh.ZError) -> MoirsError:
    """The one-line error for a Zenoh failure at open: :class:`RouterUnreachable` if it is one."""
    endpoints = get_setting(conf, "connect/endpoints") or ["tcp/127.0.0.1:7447"]
    shown = ", ".join(str(e) for e in endpoints)
    text = str(exc).split(" at /", 1)[0].strip()  # drop the Rust source location
    if "connect" in text.lower():
        return RouterUnreachable(
            f"cannot reach the Zenoh router at {shown}: is the system running? "
            "(`moirs up` starts it; --connect ENDPOINT names another router)"
        )
    return MoirsError(f"Zenoh failed (connect endpoints {shown}): {text}")


def open_client(conf: zenoh.Config) -> zenoh.Session:
    """``zenoh.open(conf)``, raising :func:`zenoh_failure`'s one-line error instead of ZError."""
    try:
        return zenoh.open(conf)
    except zenoh.ZError as exc:
        raise zenoh_failure(conf, exc) from None


MainFunction = Callable[[zenoh.Config, argparse.Namespace], int | None]


def service_cli(
    main: MainFunction,
    add_extra_arguments: Callable[[argparse.ArgumentParser], None] | None = None,
) -> tuple[Callable[[argparse.ArgumentParser], None], Callable[[argparse.Namespace], int]]:
    """``(add_arguments, run)`` for a ``moirs`` command that runs ``main(conf, args)``."""

    def add_arguments(parser: argparse.ArgumentParser) -> None:
        if add_extra_arguments is not None:
            add_extra_arguments(parser)
        add_zenoh_arguments(parser)
        parser.add_argument(
            "--log-level",
            default="info",
            choices=["debug", "info", "warning", "error"],
            help="log level (default: info)",
        )

    def run(args: argparse.Namespace) -> int:
        logging.basicConfig(
            level=args.log_level.upper(),
            format="%(asctime)s %(name)s %(levelname)s %(message)s",
        )
        if args.log_level != "debug":
            # canopen logs every SDO transfer and NMT change at INFO: noise in a service log.
            logging.getLogger("canopen").setLevel(logging.WARNING)
        zenoh.init_log_from_env_or("error")
        conf = zenoh_config_from_args(args)
        try:
            return int(main(conf, args) or 0)
        except zenoh.ZError as exc:
            # Mostly "cannot connect": one line naming the endpoint, status 1, no traceback.
            raise zenoh_failure(conf, exc) from None

    return add_arguments, run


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
    return _wait_matching(session.declare_querier(key), timeout_s)


def wait_subscribed(session: zenoh.Session, key: str, *, timeout_s: float = 5.0) -> bool:
    """Wait until some subscriber matches ``key``, as the router sees it; False on timeout.

    A put reaches only the subscribers the router knows of: a service that has just come up
    may have declared its subscriber without the declaration having reached the router yet
    (its liveliness token is no proof). A client that must not lose a put waits here, or
    sends the command as a query (:func:`command`), whose answer proves it arrived.
    """
    return _wait_matching(session.declare_publisher(key), timeout_s)


def _wait_matching(entity: zenoh.Publisher | zenoh.Querier, timeout_s: float) -> bool:
    """Poll ``entity``'s matching status until it matches (True) or ``timeout_s`` (False);
    undeclare it either way."""
    try:
        deadline = time.monotonic() + timeout_s
        # a MatchingStatus object at run time (zenoh's stubs say bool)
        while not getattr(entity.matching_status, "matching", False):
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.01)
        return True
    finally:
        entity.undeclare()


def command(session: zenoh.Session, key: str, message: Message, *, timeout_s: float = 2.0) -> Ack:
    """Send a command as a query and return its owner's :class:`Ack`.

    The put form of a command says nothing back; the query form tells accepted from refused,
    and no reply at all means nobody is listening (:class:`NoAnswerError`). A refused command
    is returned, not raised: look at ``ack.accepted``. A bad payload raises
    :class:`ReplyError` of kind ``bad_request``.
    """
    return request(session, key, Ack, message, timeout_s=timeout_s)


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
