"""``bus/trajectory`` and ``bus/stop``, as puts and as queries, with the stop first in line.

Both keys are served by raw subscribers and queryables whose callbacks do no decoding:

- every command gets its number on arrival, before any decoding: the router's timestamp of
  the sample, which is the order the commands reached the router in, or the bus's clock for
  a query (:mod:`common.fabric.ordering`: zenoh-python runs each key's callback on a thread
  of its own, so the order the callbacks run in is not the order of arrival). A trajectory
  put before a stop by the same client has a lower number;
- ``bus/stop`` (at most 4 KiB) is decoded and applied at once, in the callback: the latch is
  set and the stop motion started before the callback returns. Any sample on ``bus/stop``
  stops, even a malformed one (the reason says so): a stop button never asks for a valid form;
- ``bus/trajectory`` hands its payload, undecoded, to the ``bus-check`` thread, at most
  :data:`MAX_WAITING` at a time (more are refused at once, undecoded). That thread skips those
  a stop has cancelled, has the :class:`~.decoder.DecoderProcess` decode the rest off this
  process's GIL, and checks and starts them (:meth:`~.executor.ActuatorBus.execute`).

Under ``moirs actuator-bus`` (a client of a router), ``bus/trajectory`` is not served in this
process at all but by its child, the gateway (:mod:`.gateway`), on a Zenoh session of its
own: a trajectory's bytes never reach this process, nor this process's link to the router,
and the child sends up only the decoded arrays. The checks, the latch and every verdict stay
here, in the same code as for the in-process path above (:meth:`CommandIntake._check`).

A query gets an :class:`~common.fabric.messages.Ack`: a trajectory's ``accepted`` (with
``duration_s``) or ``refused`` and why (with ``refusal``); a stop's ``accepted`` once the arm
is stopping, with ``time_to_rest_s``. A put is answered on ``bus/status``, as before.
"""

from __future__ import annotations

import collections
import functools
import logging
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import zenoh

from common.fabric import keys
from common.fabric.exceptions import MessageError, MoirsError
from common.fabric.messages import JSON_ENCODING, Ack, ErrorReply, Stop, Trajectory
from common.fabric.ordering import order_of
from common.fabric.service import Service
from services.actuator_bus.check import TrajectoryArrays, TrajectoryRefused
from services.actuator_bus.decoder import DecoderProcess, _decode_reply, decode_arrays
from services.actuator_bus.executor import ActuatorBus
from services.actuator_bus.gateway import GatewayProcess

__all__ = ["MAX_WAITING", "CommandIntake"]

log = logging.getLogger("moirs.actuator_bus")

#: trajectories waiting to be decoded and checked; one more is refused at once. The bus runs
#: one trajectory at a time and refuses one while busy, so a longer queue only holds memory
MAX_WAITING = 4


@dataclass(slots=True)
class _Waiting:
    seq: int
    payload: zenoh.ZBytes
    query: zenoh.Query | None


class CommandIntake:
    """Serves ``bus/trajectory`` and ``bus/stop`` of ``service``'s robot for ``bus``."""

    def __init__(
        self,
        service: Service,
        bus: ActuatorBus,
        decoder: DecoderProcess | None = None,
        *,
        gateway: GatewayProcess | None = None,
    ) -> None:
        self.service, self.bus, self.decoder, self.gateway = service, bus, decoder, gateway
        robot = service.robot
        self._trajectory_key = keys.bus_trajectory(robot)
        self._stop_key = keys.bus_stop(robot)
        self._waiting: collections.deque[_Waiting] = collections.deque()
        self._cond = threading.Condition()
        self._closed = False
        session = service.session
        declared: list[tuple[str, Any, Any]] = [
            (self._stop_key, self._on_stop_sample, self._on_stop_query)
        ]
        if gateway is None:
            self._thread = threading.Thread(target=self._run, daemon=True, name="bus-check")
            self._accepted = service.track(
                session.declare_publisher(
                    keys.bus_accepted(robot), congestion_control=zenoh.CongestionControl.BLOCK
                )
            )
            declared.append(
                (self._trajectory_key, self._on_trajectory_sample, self._on_trajectory_query)
            )
        else:
            self._thread = threading.Thread(
                target=self._run_gateway, daemon=True, name="bus-gateway"
            )
        for key, on_sample, on_query in declared:
            service.track(
                session.declare_subscriber(key, service.guard(f"sample on {key}", on_sample))
            )
            service.track(
                session.declare_queryable(key, service.guard(f"query on {key}", on_query))
            )

    @property
    def accepting(self) -> bool:
        """Whether someone takes trajectories: always in process, once the gateway is up."""
        return self.gateway is None or self.gateway.ready.is_set()

    def start(self) -> CommandIntake:
        self._thread.start()
        return self

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify_all()
        if self.gateway is not None:
            self.gateway.close()
        if self._thread.is_alive():
            self._thread.join(timeout=2.0)

    # -- bus/stop: in the callback -------------------------------------------------------------
    def _seq(self, timestamp: zenoh.Timestamp | None) -> int:
        stamp = order_of(timestamp)
        return self.bus.next_seq() if stamp is None else self.bus.observe_seq(stamp)

    def _stop(self, payload: zenoh.ZBytes | None, seq: int) -> tuple[float, str]:
        """Stop (whatever the payload); returns time to rest and what was wrong with it."""
        reason, bad = "", ""
        if payload is not None and len(payload):
            try:
                reason = Stop.from_json(payload.to_bytes()).reason or ""
            except MessageError as exc:
                bad = str(exc)
                reason = "a malformed stop"
        rest_s = self.bus.stop(reason, seq)
        if self.gateway is not None:  # after the stop's status: nothing before it is decoded
            self.gateway.send({"op": "stop", "seq": self.bus.stop_seq})
        return rest_s, bad

    def _on_stop_sample(self, sample: zenoh.Sample) -> None:
        if sample.kind != zenoh.SampleKind.PUT:
            return
        # Not the stamp alone: the later of its stamp and now. A stop stamped when it was sent
        # goes at real-time priority and may overtake a trajectory sent before it, which the
        # router stamps on arrival, after the stop's stamp: such a one that reached the
        # router before now is cancelled all the same.
        stamp = order_of(sample.timestamp)
        if stamp is not None:
            self.bus.observe_seq(stamp)
        _, bad = self._stop(sample.payload, self.bus.next_seq())
        if bad:
            self.service._reject(f"sample on {self._stop_key}", MessageError(bad))

    def _on_stop_query(self, query: zenoh.Query) -> None:
        rest_s, bad = self._stop(query.payload, self.bus.next_seq())
        if bad:
            self._reply_error(query, f"{bad}; stopped all the same")
            return
        self._reply(
            query,
            Ack("accepted", "stopping", {"time_to_rest_s": rest_s, "state": self.bus.state}),
        )

    # -- bus/trajectory: handed over undecoded ---------------------------------------------------
    def _on_trajectory_sample(self, sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            self._take(self._seq(sample.timestamp), sample.payload, None)

    def _on_trajectory_query(self, query: zenoh.Query) -> None:
        seq = self.bus.next_seq()
        if query.payload is None:
            self._reply_error(query, f"a query on {self._trajectory_key} needs a Trajectory")
            return
        self._take(seq, query.payload, query)

    def _take(self, seq: int, payload: zenoh.ZBytes, query: zenoh.Query | None) -> None:
        try:
            Trajectory.check_size(len(payload))
        except MessageError as exc:
            self._refuse(query, TrajectoryRefused(f"refused: {exc}"))
            return
        with self._cond:
            if len(self._waiting) >= MAX_WAITING:
                full = True
            else:
                full = False
                self._waiting.append(_Waiting(seq, payload, query))
                self._cond.notify()
        if full:
            self._refuse(
                query,
                TrajectoryRefused(
                    f"refused: {MAX_WAITING} trajectories are already waiting to be checked"
                ),
            )

    # -- the bus-check thread --------------------------------------------------------------------
    def _run(self) -> None:
        while True:
            with self._cond:
                self._cond.wait_for(lambda: self._waiting or self._closed)
                if self._closed:
                    return
                item = self._waiting.popleft()
            try:
                self._handle(item)
            except Exception as exc:  # a bug in the check: refuse, never die
                log.exception("checking a trajectory failed")
                self._refuse(item.query, TrajectoryRefused(f"refused: internal error: {exc!r}"))

    def _handle(self, item: _Waiting) -> None:
        def decode() -> TrajectoryArrays:
            payload = item.payload.to_bytes()
            return (decode_arrays if self.decoder is None else self.decoder.decode)(payload)

        ack, error, accepted = self._check(item.seq, item.query is not None, decode)
        if item.query is not None:
            if error is not None:
                self._reply_error(item.query, error)
            elif ack is not None:
                self._reply(item.query, ack)
        if accepted:  # as sent, for the recorder and the viewer: a query reaches its owner alone
            self._accepted.put(item.payload, encoding=zenoh.Encoding(JSON_ENCODING))

    def _check(
        self, seq: int, query: bool, decode: Callable[[], TrajectoryArrays]
    ) -> tuple[Ack | None, str | None, bool]:
        """Decide on trajectory number ``seq``: start it or refuse it (said on bus/status).
        Returns the Ack for a ``query`` (or None), an error reply instead (a malformed
        query), and whether it was accepted."""
        if seq < self.bus.stop_seq:  # cancelled: not even decoded
            return self._refusal(
                query, TrajectoryRefused("refused: cancelled by a bus/stop that came after it")
            )
        try:
            arrays = decode()
        except MoirsError as exc:
            self.service._reject(f"sample on {self._trajectory_key}", exc)
            if query and isinstance(exc, MessageError):
                return None, str(exc), False
            return self._refusal(query, TrajectoryRefused(f"refused: {exc}"))
        try:
            duration_s = self.bus.execute(arrays, seq)
        except TrajectoryRefused as exc:  # put on bus/status by execute
            log.warning("%s", exc)
            return (_refusal_ack(exc) if query else None), None, False
        ack = Ack("accepted", self.bus.reason, {"duration_s": duration_s}) if query else None
        return ack, None, True

    def _refusal(self, query: bool, exc: TrajectoryRefused) -> tuple[Ack | None, str | None, bool]:
        self.bus.refuse(exc)
        return (_refusal_ack(exc) if query else None), None, False

    # -- the bus-gateway thread ------------------------------------------------------------------
    def _run_gateway(self) -> None:
        assert self.gateway is not None
        for header, body in self.gateway.frames():
            query, seq = bool(header.get("query")), self.bus.observe_seq(int(header["seq"]))
            try:
                if header["op"] == "refused":
                    verdict = self._refusal(query, TrajectoryRefused(header["reason"]))
                else:
                    verdict = self._check(seq, query, functools.partial(_decode_reply, body))
            except Exception as exc:  # a bug in the check: refuse, never die
                log.exception("checking a trajectory failed")
                verdict = self._refusal(
                    query, TrajectoryRefused(f"refused: internal error: {exc!r}")
                )
            ack, error, accepted = verdict
            self.gateway.send(
                {
                    "op": "answer",
                    "id": header["id"],
                    "ack": None if ack is None else ack.to_json().decode(),
                    "error": error,
                    "accepted": accepted,
                }
            )

    # -- answers ---------------------------------------------------------------------------------
    def _refuse(self, query: zenoh.Query | None, exc: TrajectoryRefused) -> None:
        ack, _, _ = self._refusal(query is not None, exc)
        if query is not None and ack is not None:
            self._reply(query, ack)

    def _reply(self, query: zenoh.Query, ack: Ack) -> None:
        try:
            query.reply(query.key_expr, ack.to_json(), encoding=zenoh.Encoding(JSON_ENCODING))
        finally:
            query.drop()

    def _reply_error(self, query: zenoh.Query, message: str) -> None:
        try:
            query.reply_err(
                ErrorReply("bad_request", message).to_json(),
                encoding=zenoh.Encoding(JSON_ENCODING),
            )
        finally:
            query.drop()


def _refusal_ack(exc: TrajectoryRefused) -> Ack:
    reason = str(exc) if str(exc).startswith("refused") else f"refused: {exc}"
    details: dict[str, Any] = {"refusal": exc.detail} if exc.detail else {}
    return Ack("refused", reason, details)
