"""Plug and unplug simulated modules over Zenoh: ``moirs/{robot}/sim/plug`` and ``.../unplug``.

Payloads are the :class:`~common.fabric.messages.Plug` (``{"unit": "L4(port=30)"}``) and
:class:`~common.fabric.messages.Unplug` (``{"position": 3}``) messages. Each command key takes
both forms (issue 21 item 4): a put, which says nothing back, and a query, which is answered
with an :class:`~common.fabric.messages.Ack`: ``accepted`` with the chain it made
(``details``: ``sequence``, ``model_id``, ``modules``), or ``refused`` with the reason (a bad
unit, a position off the chain). A bad payload is a ``bad_request`` error reply to a query and
a rejection in the log for a put (at most one line per key per second); the simulator goes on.

The simulator's CAN timing never waits for these commands (issue 14: a 10k/s flood of invalid
ones starved the chain for 19 s). Their samples and queries go into bounded rings inside Zenoh
(:data:`SimControl.RING`, the oldest dropped first; a dropped query gets no reply), so no
Python runs on Zenoh's receive path for them, and one worker thread, apart from the chain's
receive thread, takes them out at most :data:`SimControl.MAX_RATE_HZ` times a second: the size
check, then the decoding, then the chain. Of the items at the heads of the rings, the one the
router stamped first goes first (:func:`~common.fabric.ordering.order_of`): a plug put right
before an unplug is applied first.

The simulator reports its state on ``status/sim``: ``ready`` on the model id of the chain it
simulates (what is physically plugged), ``waiting`` while no module is plugged. A system is
ready when discovery has caught up with it (docs/architecture.md).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Any

import zenoh

from common.fabric import keys
from common.fabric.closing import Closing
from common.fabric.exceptions import MessageError, SequenceError
from common.fabric.lifecycle import StatusReporter
from common.fabric.messages import Ack, Message, Plug, Unplug
from common.fabric.ordering import ntp64_now, order_of
from common.fabric.service import Service
from common.model.sequence import format_sequence, model_id
from simulator.chain import SimChain

__all__ = ["SimControl"]


class SimControl(Closing):
    """Serves the plug/unplug keys of ``service``'s robot for ``chain``, in both forms."""

    #: samples (and queries) each key's ring holds while the worker is busy; older ones dropped
    RING = 8
    #: commands applied at most this often per second (a person plugs about once a second)
    MAX_RATE_HZ = 500.0
    #: seconds the worker sleeps when every ring is empty
    POLL_S = 0.01
    #: ... and once no command came for :attr:`IDLE_S`: a first plug waits up to 50 ms
    #: (discovery's probe takes up to 100 ms more), and an idle simulator wakes 20 times a
    #: second for it, not 100 (issue 22)
    IDLE_POLL_S = 0.05
    IDLE_S = 1.0

    def __init__(
        self, service: Service, chain: SimChain, status: StatusReporter | None = None
    ) -> None:
        self.chain = chain
        self.service = service
        self.status = status if status is not None else StatusReporter(service)
        self.handled = 0  # commands taken out of the rings, good or bad
        self._stop = threading.Event()
        self._inputs: list[tuple[Any, Callable[[Any], None]]] = []
        for key, message_type, apply in (
            (keys.sim_plug(service.robot), Plug, self._on_plug),
            (keys.sim_unplug(service.robot), Unplug, self._on_unplug),
        ):
            subscriber = service.track(
                service.session.declare_subscriber(key, zenoh.handlers.RingChannel(self.RING))
            )
            queryable = service.track(
                service.session.declare_queryable(key, zenoh.handlers.RingChannel(self.RING))
            )
            on_sample = service.guard(f"sample on {key}", self._decoder(key, message_type, apply))
            self._inputs.append((subscriber, on_sample))
            self._inputs.append((queryable, self._answerer(key, message_type, apply)))
        self._report()
        self._thread = threading.Thread(target=self._run, name="sim-control", daemon=True)
        self._thread.start()
        # Tracked last, so undeclared first: the worker stops before its rings go away.
        service.track(self)

    def _decoder(
        self, key: str, message_type: type[Message], apply: Callable[[Any], Ack]
    ) -> Callable[[zenoh.Sample], None]:
        def handle(sample: zenoh.Sample) -> None:
            if sample.kind != zenoh.SampleKind.PUT:
                return
            message_type.check_size(len(sample.payload))  # before copying or decoding
            self.service.run_put(key, apply, message_type.from_json(sample.payload.to_bytes()))

        return handle

    def _answerer(
        self, key: str, message_type: type[Message], apply: Callable[[Any], Ack]
    ) -> Callable[[zenoh.Query], None]:
        def handle(query: zenoh.Query) -> None:
            try:
                self.service.answer(
                    query, key, lambda message, _q: _acknowledged(apply, message), message_type
                )
            finally:
                query.drop()  # the reply is final now, not when Python collects the query

        return handle

    def _run(self) -> None:
        gap_s = 1.0 / self.MAX_RATE_HZ
        # One item looked at per ring; the oldest of them by the router's stamp goes first, so
        # that a plug put right before an unplug is applied first (each key has its own ring)
        ahead: list[tuple[int, Any] | None] = [None] * len(self._inputs)
        last_s = time.monotonic()
        while not self._stop.is_set() and not self.service.stop_event.is_set():
            try:
                if not self._look(ahead):
                    idle = time.monotonic() - last_s >= self.IDLE_S
                    self._stop.wait(self.IDLE_POLL_S if idle else self.POLL_S)
                    continue
                last_s = time.monotonic()
                # A ring looked at before its item arrived is empty yet, though that item may
                # be older than one found in a later ring: both came in on one receiving
                # thread, the older first. Now that one is found, every older one is in its
                # ring: look once more, or an unplug could overtake the plug before it.
                self._look(ahead)
            except (zenoh.ZError, RuntimeError):  # undeclared as the service exits
                return
            waiting = [(entry[0], k) for k, entry in enumerate(ahead) if entry is not None]
            _, k = min(waiting)
            entry, ahead[k] = ahead[k], None
            assert entry is not None
            self.handled += 1
            self._inputs[k][1](entry[1])
            del entry  # holds no sample or query until the next one
            time.sleep(gap_s)  # bounds the work a flood can cause, and yields the GIL

    def _look(self, ahead: list[tuple[int, Any] | None]) -> bool:
        """Fill each empty place of ``ahead`` from its ring; whether any place is full."""
        for k, (source, _handler) in enumerate(self._inputs):
            if ahead[k] is None:
                item = source.try_recv()
                if item is not None:
                    stamp = order_of(getattr(item, "timestamp", None))  # a query has none
                    ahead[k] = (ntp64_now() if stamp is None else stamp, item)
        return any(entry is not None for entry in ahead)

    def close(self) -> None:
        self._stop.set()
        if self._thread is not threading.current_thread():
            self._thread.join(timeout=2.0)

    undeclare = close  # as the service undeclares what it tracks

    def _chain_details(self) -> dict[str, Any]:
        seq = self.chain.sequence
        return {
            "sequence": format_sequence(seq) if seq.units else "",
            "model_id": model_id(seq) if seq.units else None,
            "modules": len(seq.units),
        }

    def _report(self) -> None:
        details = self._chain_details()
        if details["model_id"] is None:
            self.status.report("waiting", None, "no module plugged")
        else:
            self.status.report("ready", details["model_id"], f"simulating {details['sequence']}")

    def _on_plug(self, message: Message) -> Ack:
        assert isinstance(message, Plug)
        try:
            module = self.chain.plug(message.unit)
        except (SequenceError, ValueError) as exc:
            raise MessageError(f"cannot plug {message.unit!r}: {exc}") from None
        self.service.log.info("plugged %s at position %d", module.unit, len(self.chain.modules))
        self._report()
        return Ack("accepted", f"plugged {module.unit}", details=self._chain_details())

    def _on_unplug(self, message: Message) -> Ack:
        assert isinstance(message, Unplug)
        try:
            removed = self.chain.unplug(message.position)
        except ValueError as exc:
            raise MessageError(str(exc)) from None
        units = ", ".join(str(m.unit) for m in removed)
        self.service.log.info("unplugged %s", units)
        self._report()
        return Ack("accepted", f"unplugged {units}", details=self._chain_details())


def _acknowledged(apply: Callable[[Any], Ack], message: Message) -> Ack:
    """A refusal of a well-formed command is an Ack, not an error reply."""
    try:
        return apply(message)
    except MessageError as exc:
        return Ack("refused", str(exc))
