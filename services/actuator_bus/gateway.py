"""``bus/trajectory`` received, decoded and answered by a child process of the bus.

A trajectory may be 16 MiB of JSON. In the bus process even its bytes cost: zenoh-python's
``ZBytes.to_bytes()`` copies them holding the GIL (8-27 ms for 10.9 MB here), and a flood of
them through the bus's link to the router queues the stop, the CAN frames and the statuses
behind it. So under ``moirs actuator-bus`` (a client of a router) the bus starts this child
(``python -m services.actuator_bus.gateway``, at niceness :data:`CHILD_NICE`), which opens a
Zenoh session of its own with the bus's flags and config file (so the same certificate and
ACL rights), and there declares the subscriber and queryable of ``bus/trajectory`` and the
publisher of ``bus/accepted``. The bus process never sees a trajectory's bytes: only the
decoded arrays of the few it checks, read from a pipe (a read releases the GIL).

What each side does (the bus's side is :class:`~.intake.CommandIntake`):

- the child numbers each command on arrival (the router's stamp of a sample, the clock for a
  query, as :mod:`.intake` does), refuses at once one over the size limit or one more than
  ``MAX_WAITING``, skips those under the latest stop's number, decodes the rest
  (:func:`~.decoder.decode_arrays`) and sends them up;
- the bus checks and starts them, says every verdict on ``bus/status`` and sends it down: the
  child answers a query with it and puts an accepted payload, as sent, on ``bus/accepted``;
- the bus sends each stop's number down, so that nothing queued before it is even decoded.

Frames, both ways: an 8-byte little-endian length, then a 4-byte header length, a JSON header
(``{"op": ...}``) and a body (after ``trajectory``, the decoder's reply: :mod:`.decoder`).
Up: ``ready``, ``trajectory`` and ``refused``, each with ``id``, ``seq`` and ``query``. Down:
``answer`` (``id``, ``ack``, ``error``, ``accepted``) and ``stop`` (``seq``).

If the child dies, the bus says so in its log, reports itself ``loading`` (no one is there to
take a trajectory: a put is lost, a query unanswered) and starts a new one after
:attr:`GatewayProcess.RESTART_DELAY_S`.
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import json
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import IO, Any

import zenoh

from common.fabric import keys
from common.fabric.exceptions import MessageError
from common.fabric.messages import JSON_ENCODING, ErrorReply, Trajectory
from common.fabric.ordering import ntp64_now, order_of
from services.actuator_bus.decoder import _HEADER, _LEN, _encode_reply, _read_exactly

__all__ = ["CHILD_NICE", "GatewayProcess", "read_frame", "write_frame"]

log = logging.getLogger("moirs.actuator_bus")

_REPO = Path(__file__).resolve().parents[2]
#: decoding is background work: it must not take the CPU from the bus's timing loop, the
#: drives' simulator or anything else that keeps time on a busy box
CHILD_NICE = 5


def write_frame(stream: IO[bytes], header: dict[str, Any], body: bytes = b"") -> None:
    head = json.dumps(header).encode()
    stream.write(_LEN.pack(_HEADER.size + len(head) + len(body)) + _HEADER.pack(len(head)))
    stream.write(head)
    if body:
        stream.write(body)
    stream.flush()


def read_frame(stream: IO[bytes]) -> tuple[dict[str, Any], bytes]:
    """The next frame's header and body; raises EOFError when the other side is gone."""
    (size,) = _LEN.unpack(_read_exactly(stream, _LEN.size))
    frame = _read_exactly(stream, size)
    (head_len,) = _HEADER.unpack_from(frame)
    header = json.loads(frame[_HEADER.size : _HEADER.size + head_len])
    return header, frame[_HEADER.size + head_len :]


class GatewayProcess:
    """The bus's side: starts the child, reads what it sends up, restarts it when it dies."""

    #: after the child died, before the next one starts (s): a child that dies at once
    #: (a bad config) must not spin
    RESTART_DELAY_S = 0.5
    #: how long a closing child gets before it is killed (s)
    CLOSE_TIMEOUT_S = 2.0

    def __init__(
        self, robot: str, zenoh_args: Sequence[str], on_ready: Callable[[bool], None]
    ) -> None:
        self.robot, self.zenoh_args, self._on_ready = robot, list(zenoh_args), on_ready
        self.ready = threading.Event()
        self._write_lock = threading.Lock()
        self._process: subprocess.Popen[bytes] | None = None
        self._closed = False

    def _spawn(self) -> subprocess.Popen[bytes]:
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join(p for p in (str(_REPO), env.get("PYTHONPATH", "")) if p)
        argv = [sys.executable, "-m", "services.actuator_bus.gateway", "--robot", self.robot]
        return subprocess.Popen(
            [*argv, *self.zenoh_args], stdin=subprocess.PIPE, stdout=subprocess.PIPE, env=env
        )

    def frames(self) -> Any:
        """Every frame the child sends up (``ready`` is handled here), across restarts, until
        :meth:`close`."""
        while not self._closed:
            process = self._process = self._spawn()
            assert process.stdout is not None
            try:
                while True:
                    header, body = read_frame(process.stdout)
                    if header.get("op") == "ready":
                        self.ready.set()
                        self._on_ready(True)
                    else:
                        yield header, body
            except (EOFError, OSError, ValueError):
                pass
            self.ready.clear()
            self._on_ready(False)
            rc = process.wait()
            if self._closed:
                return
            log.warning(
                "the trajectory gateway exited (status %s); a new one in %g s",
                rc,
                self.RESTART_DELAY_S,
            )
            time.sleep(self.RESTART_DELAY_S)

    def send(self, header: dict[str, Any]) -> None:
        """Send ``header`` down; lost (with the child) if the child is gone."""
        process = self._process
        if process is None or process.stdin is None:
            return
        # a dead child's pipe raises: frames() restarts it
        with self._write_lock, contextlib.suppress(OSError, ValueError):
            write_frame(process.stdin, header)

    def close(self) -> None:
        self._closed = True
        process = self._process
        if process is None:
            return
        with self._write_lock, contextlib.suppress(OSError):
            if process.stdin is not None:
                process.stdin.close()  # the child's end of input: it closes and exits
        try:
            process.wait(timeout=self.CLOSE_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()


# -- the child ------------------------------------------------------------------------------


class _Child:
    """The child's side: a Zenoh session's ``bus/trajectory``, and the pipe to the bus."""

    def __init__(self, session: zenoh.Session, robot: str, up: IO[bytes]) -> None:
        from services.actuator_bus.intake import MAX_WAITING

        self.max_waiting = MAX_WAITING
        self._up, self._up_lock = up, threading.Lock()
        self._key = keys.bus_trajectory(robot)
        self._cond = threading.Condition()
        self._waiting: collections.deque[tuple[int, int, zenoh.ZBytes, zenoh.Query | None]]
        self._waiting = collections.deque()
        self._pending: dict[int, tuple[zenoh.ZBytes | None, zenoh.Query | None]] = {}
        self._ids = 0
        self._stop_seq = 0
        self._closed = False
        self._accepted = session.declare_publisher(
            keys.bus_accepted(robot), congestion_control=zenoh.CongestionControl.BLOCK
        )
        self._entities: list[Any] = [
            session.declare_subscriber(self._key, self._on_sample),
            session.declare_queryable(self._key, self._on_query),
            self._accepted,
        ]

    def _send(self, header: dict[str, Any], body: bytes = b"") -> None:
        with self._up_lock:
            write_frame(self._up, header, body)

    # -- Zenoh callbacks -----------------------------------------------------------------------
    def _on_sample(self, sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            stamp = order_of(sample.timestamp)
            self._take(ntp64_now() if stamp is None else stamp, sample.payload, None)

    def _on_query(self, query: zenoh.Query) -> None:
        seq = ntp64_now()
        if query.payload is None:
            message = f"a query on {self._key} needs a Trajectory"
            query.reply_err(
                ErrorReply("bad_request", message).to_json(),
                encoding=zenoh.Encoding(JSON_ENCODING),
            )
            query.drop()
            return
        self._take(seq, query.payload, query)

    def _take(self, seq: int, payload: zenoh.ZBytes, query: zenoh.Query | None) -> None:
        with self._cond:
            self._ids += 1
            item_id = self._ids
        try:
            Trajectory.check_size(len(payload))
        except MessageError as exc:
            self._refused(item_id, seq, query, f"refused: {exc}")
            return
        with self._cond:
            full = len(self._waiting) >= self.max_waiting
            if not full:
                self._waiting.append((item_id, seq, payload, query))
                self._cond.notify()
        if full:
            reason = f"refused: {self.max_waiting} trajectories are already waiting to be checked"
            self._refused(item_id, seq, query, reason)

    def _refused(self, item_id: int, seq: int, query: zenoh.Query | None, reason: str) -> None:
        with self._cond:
            self._pending[item_id] = (None, query)
        self._send(
            {
                "op": "refused",
                "id": item_id,
                "seq": seq,
                "query": query is not None,
                "reason": reason,
            }
        )

    # -- the decoding thread -------------------------------------------------------------------
    def decode_loop(self) -> None:
        while True:
            with self._cond:
                self._cond.wait_for(lambda: self._waiting or self._closed)
                if self._closed:
                    return
                item_id, seq, payload, query = self._waiting.popleft()
                cancelled = seq < self._stop_seq
            if cancelled:  # not even decoded
                reason = "refused: cancelled by a bus/stop that came after it"
                self._refused(item_id, seq, query, reason)
                continue
            with self._cond:
                self._pending[item_id] = (payload, query)
            meta = {"op": "trajectory", "id": item_id, "seq": seq, "query": query is not None}
            self._send(meta, _encode_reply(payload.to_bytes()))

    # -- what the bus sends down ---------------------------------------------------------------
    def on_frame(self, header: dict[str, Any]) -> None:
        if header.get("op") == "stop":
            with self._cond:
                self._stop_seq = max(self._stop_seq, int(header["seq"]))
            return
        with self._cond:
            payload, query = self._pending.pop(int(header["id"]), (None, None))
        if query is not None:
            try:
                if header.get("error"):
                    query.reply_err(
                        ErrorReply("bad_request", header["error"]).to_json(),
                        encoding=zenoh.Encoding(JSON_ENCODING),
                    )
                elif header.get("ack"):
                    query.reply(
                        query.key_expr,
                        str(header["ack"]).encode(),  # the Ack's JSON, as the bus wrote it
                        encoding=zenoh.Encoding(JSON_ENCODING),
                    )
            finally:
                query.drop()
        if header.get("accepted") and payload is not None:
            # as sent, for the recorder and the viewer: a query reaches its owner alone
            self._accepted.put(payload, encoding=zenoh.Encoding(JSON_ENCODING))

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify_all()
        for entity in reversed(self._entities):
            entity.undeclare()


def _main(argv: Sequence[str] | None = None) -> int:  # pragma: no cover (the child)
    from common.fabric.zenoh_conf import add_zenoh_arguments, zenoh_config_from_args

    parser = argparse.ArgumentParser(prog="python -m services.actuator_bus.gateway")
    add_zenoh_arguments(parser)
    args = parser.parse_args(argv)
    logging.basicConfig(level="WARNING", format="%(asctime)s %(name)s %(levelname)s %(message)s")
    os.nice(CHILD_NICE)
    # The bus ends this process (it closes the pipe, then kills it if need be); a signal to
    # the whole group (the supervisor's SIGTERM, a terminal's Ctrl-C) must not end it first,
    # or the bus, still running, would see its gateway die and start another
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, signal.SIG_IGN)
    down, up = sys.stdin.buffer, sys.stdout.buffer
    with zenoh.open(zenoh_config_from_args(args)) as session:
        child = _Child(session, args.robot, up)
        threading.Thread(target=child.decode_loop, daemon=True, name="gateway-decode").start()
        child._send({"op": "ready"})
        try:
            while True:
                header, _ = read_frame(down)
                child.on_frame(header)
        except EOFError:
            pass  # the bus closed its end: it is stopping, or gone
        finally:
            child.close()
    return 0


if __name__ == "__main__":
    sys.exit(_main())
