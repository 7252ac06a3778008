"""One simulated joint module: a CANopen ``LocalNode`` behind an LSS slave and a bus switch.

A :class:`SimModule` powers up with no node id (0xFF), answering LSS only. When LSS activates
an id it builds a canopen ``LocalNode`` with that id (SDO server, PDO, NMT, heartbeat), sends
its boot-up, and closes its downstream switch (:attr:`SimModule.switch_closed`). The chain
(:mod:`simulator.chain`) decides which frames reach it and carries what it sends.

Hooks for drive behaviour: ``drive_factory(node)`` is called with each new ``LocalNode``;
the default is :func:`simulator.drive402.ideal_drive`.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import can
import canopen

from common.canbus.objects import (
    COB_LSS_RX,
    COB_LSS_TX,
    COB_NMT,
    DEFAULT_HEARTBEAT_MS,
    NODE_ID_UNCONFIGURED,
    PRODUCT_CODES,
    REVISION_NUMBER,
    VENDOR_ID,
    ModuleDescriptor,
    ModuleIdentity,
    build_object_dictionary,
)
from common.model.sequence import Unit
from simulator.drive402 import ideal_drive
from simulator.lss import LssSlave
from simulator.periodic import PeriodicFrame

if TYPE_CHECKING:
    from simulator.chain import SimChain

__all__ = ["DriveFactory", "SimModule"]

log = logging.getLogger("moirs.sim.module")

DriveFactory = Callable[[canopen.LocalNode], Any]
_NMT_RESET_NODE, _NMT_RESET_COMMUNICATION = 0x81, 0x82


class _ModuleNetwork(canopen.Network):
    """The canopen network of one module: it sends through the module, never to a bus directly."""

    def __init__(self, module: SimModule) -> None:
        super().__init__(bus=None)
        self.unsubscribe(COB_LSS_RX)  # the LSS *master* listener canopen adds by default
        self._module = module

    def send_message(self, can_id: int, data: bytes, remote: bool = False) -> None:
        self._module.transmit(
            can.Message(
                arbitration_id=can_id,
                data=bytes(data or b""),
                is_extended_id=can_id > 0x7FF,
                is_remote_frame=remote,
            )
        )

    def send_periodic(  # type: ignore[override]
        self, can_id: int, data: bytes, period: float, remote: bool = False
    ) -> PeriodicFrame:
        # Through the chain (faults and unplugging apply), on a clock shared by the period.
        msg = can.Message(arbitration_id=can_id, data=bytes(data or b""), is_extended_id=False)
        return PeriodicFrame(self._module, msg, period)


class SimModule:
    """A joint module of ``unit``'s kind and type, with twists in its descriptor 0x2000."""

    def __init__(
        self,
        unit: Unit,
        serial_number: int,
        *,
        heartbeat_ms: int = DEFAULT_HEARTBEAT_MS,
        drive_factory: DriveFactory | None = ideal_drive,
    ) -> None:
        if unit.kind not in PRODUCT_CODES:
            raise ValueError(f"module kind {unit.kind!r} has no product code (expected H or L)")
        self.unit = unit
        self.identity = ModuleIdentity(
            VENDOR_ID, PRODUCT_CODES[unit.kind], REVISION_NUMBER, serial_number
        )
        self.descriptor = ModuleDescriptor.from_unit(
            unit.kind, unit.k, unit.pivot_deg, unit.port_deg
        )
        self.heartbeat_ms = heartbeat_ms
        self.drive_factory = drive_factory
        self.node: canopen.LocalNode | None = None
        self.drive: Any = None
        self.chain: SimChain | None = None
        #: fault: the module answers nothing and sends nothing (a hung firmware)
        self.muted = False
        self._lock = threading.RLock()
        self.lss = LssSlave(self.identity, self._send_lss, self._activate, self._takes_part_in_lss)

    def __repr__(self) -> str:
        return f"SimModule({self.unit}, serial={self.identity.serial}, node_id={self.node_id})"

    @property
    def node_id(self) -> int | None:
        """The active node id, None while unconfigured."""
        nid = self.lss.active_node_id
        return None if nid == NODE_ID_UNCONFIGURED else nid

    @property
    def switch_closed(self) -> bool:
        """The downstream bus switch: closed once the module has a node id (design.md §4)."""
        return self.node_id is not None

    # -- power --------------------------------------------------------------------------------
    def power_up(self, chain: SimChain) -> None:
        with self._lock:
            self.chain = chain
            self.lss.reset()

    def power_off(self) -> None:
        with self._lock:
            self._drop_node()
            self.lss.reset()
            self.chain = None

    def _drop_node(self) -> None:
        if self.node is not None:
            self.node.nmt.stop_heartbeat()
            self.node.remove_network()
            self.node = None
            self.drive = None

    def _activate(self, node_id: int) -> None:
        with self._lock:
            self._drop_node()
            od = build_object_dictionary(
                self.identity, self.descriptor, node_id=node_id, heartbeat_ms=self.heartbeat_ms
            )
            node = canopen.LocalNode(node_id, od)
            network = _ModuleNetwork(self)
            node.associate_network(network)
            network.subscribe(COB_NMT, self._on_nmt)
            self.node = node
            if self.drive_factory is not None:
                self.drive = self.drive_factory(node)
            self._boot()

    def _boot(self) -> None:
        assert self.node is not None
        self.node.nmt.stop_heartbeat()
        self.node.nmt.send_command(_NMT_RESET_COMMUNICATION)  # INITIALISING: sends the boot-up
        self.node.nmt.send_command(0x80)  # autonomous PRE-OPERATIONAL: starts the heartbeat

    def _on_nmt(self, can_id: int, data: bytearray, timestamp: float) -> None:
        # canopen's NmtSlave only changes its state on a reset; a real module reboots.
        if (
            len(data) >= 2
            and data[0] in (_NMT_RESET_NODE, _NMT_RESET_COMMUNICATION)
            and (data[1] in (0, self.node_id))
        ):
            self._boot()

    def _takes_part_in_lss(self) -> bool:
        return self.node is None or self.node.nmt.state == "STOPPED"

    # -- faults ---------------------------------------------------------------------------------
    def stop_heartbeat(self) -> None:
        """Fault: the module keeps answering SDO but stops its heartbeat."""
        with self._lock:
            if self.node is not None:
                self.node.nmt.stop_heartbeat()

    def restart_heartbeat(self) -> None:
        with self._lock:
            if self.node is not None:
                self.node.nmt.start_heartbeat(self.heartbeat_ms)

    # -- frames ---------------------------------------------------------------------------------
    def on_frame(self, msg: can.Message) -> None:
        """A frame that reached this module (the chain applies the switch rule)."""
        if self.muted or msg.is_error_frame:
            return
        with self._lock:
            if msg.arbitration_id == COB_LSS_TX:
                self.lss.on_request(bytes(msg.data))
            elif self.node is not None and not msg.is_remote_frame:
                self.node.network.notify(msg.arbitration_id, bytearray(msg.data), msg.timestamp)

    def transmit(self, msg: can.Message) -> None:
        chain = self.chain
        if chain is not None and not self.muted:
            chain.transmit(self, msg)

    def _send_lss(self, data: bytes) -> None:
        self.transmit(can.Message(arbitration_id=COB_LSS_RX, data=data, is_extended_id=False))
