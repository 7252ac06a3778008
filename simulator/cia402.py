"""A basic CiA 402 drive for a simulated module: the power state machine and an ideal CSP axis.

It keeps 0x6041 in step with 0x6040 writes (by SDO or RPDO2), takes 0x607A from RPDO1, and on
every SYNC in *Operation enabled* calls :meth:`Cia402Drive.step` and sends TPDO1 (position,
velocity) and TPDO2 (torque, statusword). ``step`` follows the target exactly; a subclass that
integrates the arm's dynamics (e.g. pinocchio's ABA) overrides it and sets ``position``,
``velocity`` and ``torque_permille``.
"""

from __future__ import annotations

import struct
import time
from typing import TYPE_CHECKING

from common.canbus.objects import (
    COB_RPDO1,
    COB_RPDO2,
    COB_SYNC,
    COB_TPDO1,
    COB_TPDO2,
    CONTROLWORD,
    POSITION_ACTUAL_VALUE,
    STATUSWORD,
    TARGET_POSITION,
    TORQUE_ACTUAL_VALUE,
    VELOCITY_ACTUAL_VALUE,
)

if TYPE_CHECKING:
    import canopen

__all__ = [
    "SW_FAULT",
    "SW_OPERATION_ENABLED",
    "SW_READY_TO_SWITCH_ON",
    "SW_SWITCHED_ON",
    "SW_SWITCH_ON_DISABLED",
    "Cia402Drive",
]

# statusword values of the power states (bits 0-3, 5, 6; bit 4 voltage enabled set when on)
SW_SWITCH_ON_DISABLED = 0x0040
SW_READY_TO_SWITCH_ON = 0x0021
SW_SWITCHED_ON = 0x0033
SW_OPERATION_ENABLED = 0x0037
SW_FAULT = 0x0008


def _next_state(state: int, cw: int) -> int:
    if state == SW_FAULT:
        return SW_SWITCH_ON_DISABLED if cw & 0x80 else SW_FAULT
    if not cw & 0x02 or not cw & 0x04:  # disable voltage, quick stop
        return SW_SWITCH_ON_DISABLED
    command = cw & 0x0F
    if command in (0x06, 0x0E):  # shutdown
        return SW_READY_TO_SWITCH_ON
    if command == 0x07 and state != SW_SWITCH_ON_DISABLED:  # switch on / disable operation
        return SW_SWITCHED_ON
    if command == 0x0F and state in (SW_SWITCHED_ON, SW_OPERATION_ENABLED):
        return SW_OPERATION_ENABLED
    return state


class Cia402Drive:
    """The 402 behaviour of one module's ``LocalNode``, in drive units (µrad, µrad/s, ‰)."""

    def __init__(self, node: canopen.LocalNode) -> None:
        self.node = node
        node_id: int = node.id or 0
        self.node_id = node_id
        self.state = SW_SWITCH_ON_DISABLED
        self.position = 0
        self.velocity = 0
        self.torque_permille = 0
        self.target = 0
        self._last_sync_ns: int | None = None
        node.add_write_callback(self._on_write)
        node.add_read_callback(self._on_read)
        network = node.network
        network.subscribe(COB_SYNC, self._on_sync)
        network.subscribe(COB_RPDO1 + node_id, self._on_rpdo1)
        network.subscribe(COB_RPDO2 + node_id, self._on_rpdo2)

    def _on_write(self, index: int, subindex: int, od: object, data: bytes) -> None:
        if index == CONTROLWORD:
            self.state = _next_state(self.state, struct.unpack_from("<H", data)[0])
        elif index == TARGET_POSITION:
            self.target = struct.unpack_from("<i", data)[0]

    def _on_read(self, index: int, subindex: int, od: object) -> int | None:
        return {
            STATUSWORD: self.state,
            POSITION_ACTUAL_VALUE: self.position,
            VELOCITY_ACTUAL_VALUE: self.velocity,
            TORQUE_ACTUAL_VALUE: self.torque_permille,
        }.get(index)

    def _on_rpdo1(self, can_id: int, data: bytearray, timestamp: float) -> None:
        if len(data) >= 4:
            self.target = struct.unpack_from("<i", data)[0]

    def _on_rpdo2(self, can_id: int, data: bytearray, timestamp: float) -> None:
        if len(data) >= 2:
            self.state = _next_state(self.state, struct.unpack_from("<H", data)[0])

    def _on_sync(self, can_id: int, data: bytearray, timestamp: float) -> None:
        now = time.monotonic_ns()
        dt_ns = 0 if self._last_sync_ns is None else now - self._last_sync_ns
        self._last_sync_ns = now
        if self.state != SW_OPERATION_ENABLED:
            return
        self.step(dt_ns)
        send = self.node.network.send_message
        send(COB_TPDO1 + self.node_id, struct.pack("<ii", self.position, self.velocity))
        send(COB_TPDO2 + self.node_id, struct.pack("<hH", self.torque_permille, self.state))

    def step(self, dt_ns: int) -> None:
        """Advance the axis by one cycle; the ideal drive reaches the target in one cycle."""
        self.velocity = round((self.target - self.position) * 1e9 / dt_ns) if dt_ns > 0 else 0
        self.position = self.target
