"""Plug and unplug simulated modules over Zenoh: ``moirs/{robot}/sim/plug`` and ``.../unplug``.

Payloads are the :class:`~common.fabric.messages.Plug` (``{"unit": "L4(port=30)"}``) and
:class:`~common.fabric.messages.Unplug` (``{"position": 3}``) messages. A bad payload, a bad
unit or a position off the chain is logged as a rejection by
:class:`~common.fabric.service.Service` (at most one line per key per second); the simulator
goes on.

The simulator's CAN timing never waits for these commands (issue 14: a 10k/s flood of invalid
ones starved the chain for 19 s). Their samples go into a bounded ring inside Zenoh
(:data:`SimControl.RING`, the oldest dropped first), so no Python runs on Zenoh's receive path
for them, and one worker thread, apart from the chain's receive thread, takes them out at most
:data:`SimControl.MAX_RATE_HZ` times a second: the size check, then the decoding, then the
chain.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

import zenoh

from common.fabric import keys
from common.fabric.closing import Closing
from common.fabric.exceptions import MessageError, SequenceError
from common.fabric.messages import Message, Plug, Unplug
from common.fabric.service import Service
from simulator.chain import SimChain

__all__ = ["SimControl"]


class SimControl(Closing):
    """Subscribes ``service``'s session to the plug/unplug keys of its robot for ``chain``."""

    #: samples each key's ring holds while the worker is busy; older ones are dropped
    RING = 8
    #: commands applied at most this often per second (a person plugs about once a second)
    MAX_RATE_HZ = 500.0
    #: seconds the worker sleeps when both rings are empty
    POLL_S = 0.01

    def __init__(self, service: Service, chain: SimChain) -> None:
        self.chain = chain
        self.service = service
        self.handled = 0  # commands taken out of the rings, good or bad
        self._stop = threading.Event()
        self._inputs: list[
            tuple[zenoh.Subscriber[zenoh.Handler[zenoh.Sample]], Callable[[zenoh.Sample], None]]
        ] = []
        for key, message_type, apply in (
            (keys.sim_plug(service.robot), Plug, self._on_plug),
            (keys.sim_unplug(service.robot), Unplug, self._on_unplug),
        ):
            subscriber = service.track(
                service.session.declare_subscriber(key, zenoh.handlers.RingChannel(self.RING))
            )
            handler = service.guard(f"sample on {key}", self._decoder(message_type, apply))
            self._inputs.append((subscriber, handler))
        self._thread = threading.Thread(target=self._run, name="sim-control", daemon=True)
        self._thread.start()
        # Tracked last, so undeclared first: the worker stops before its rings go away.
        service.track(self)

    @staticmethod
    def _decoder(
        message_type: type[Message], apply: Callable[[Message], None]
    ) -> Callable[[zenoh.Sample], None]:
        def handle(sample: zenoh.Sample) -> None:
            if sample.kind != zenoh.SampleKind.PUT:
                return
            message_type.check_size(len(sample.payload))  # before copying or decoding
            apply(message_type.from_json(sample.payload.to_bytes()))

        return handle

    def _run(self) -> None:
        gap_s = 1.0 / self.MAX_RATE_HZ
        while not self._stop.is_set() and not self.service.stop_event.is_set():
            idle = True
            for subscriber, handler in self._inputs:
                try:
                    sample = subscriber.try_recv()
                except (zenoh.ZError, RuntimeError):  # undeclared as the service exits
                    return
                if sample is None:
                    continue
                idle = False
                self.handled += 1
                handler(sample)
                time.sleep(gap_s)  # bounds the work a flood can cause, and yields the GIL
            if idle:
                self._stop.wait(self.POLL_S)

    def close(self) -> None:
        self._stop.set()
        if self._thread is not threading.current_thread():
            self._thread.join(timeout=2.0)

    undeclare = close  # as the service undeclares what it tracks

    def _on_plug(self, message: Message) -> None:
        assert isinstance(message, Plug)
        try:
            module = self.chain.plug(message.unit)
        except (SequenceError, ValueError) as exc:
            raise MessageError(f"cannot plug {message.unit!r}: {exc}") from None
        self.service.log.info("plugged %s at position %d", module.unit, len(self.chain.modules))

    def _on_unplug(self, message: Message) -> None:
        assert isinstance(message, Unplug)
        try:
            removed = self.chain.unplug(message.position)
        except ValueError as exc:
            raise MessageError(str(exc)) from None
        self.service.log.info("unplugged %s", ", ".join(str(m.unit) for m in removed))
