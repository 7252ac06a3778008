"""Plug and unplug simulated modules over Zenoh: ``moirs/{robot}/sim/plug`` and ``.../unplug``.

Payloads are the :class:`~common.fabric.messages.Plug` (``{"unit": "L4(port=30)"}``) and
:class:`~common.fabric.messages.Unplug` (``{"position": 3}``) messages. A bad payload, a bad
unit or a
position off the chain is logged as a rejection by :class:`~common.fabric.service.Service`; the
simulator goes on.
"""

from __future__ import annotations

import zenoh

from common.fabric import keys
from common.fabric.exceptions import MessageError, SequenceError
from common.fabric.messages import Plug, Unplug
from common.fabric.service import Service
from simulator.chain import SimChain

__all__ = ["SimControl"]


class SimControl:
    """Subscribes ``service``'s session to the plug/unplug keys of its robot for ``chain``."""

    def __init__(self, service: Service, chain: SimChain) -> None:
        self.chain = chain
        self.service = service
        service.subscribe(keys.sim_plug(service.robot), self._on_plug, Plug)
        service.subscribe(keys.sim_unplug(service.robot), self._on_unplug, Unplug)

    def _on_plug(self, message: Plug, sample: zenoh.Sample) -> None:
        try:
            module = self.chain.plug(message.unit)
        except (SequenceError, ValueError) as exc:
            raise MessageError(f"cannot plug {message.unit!r}: {exc}") from None
        self.service.log.info("plugged %s at position %d", module.unit, len(self.chain.modules))

    def _on_unplug(self, message: Unplug, sample: zenoh.Sample) -> None:
        try:
            removed = self.chain.unplug(message.position)
        except ValueError as exc:
            raise MessageError(str(exc)) from None
        self.service.log.info("unplugged %s", ", ".join(str(m.unit) for m in removed))
