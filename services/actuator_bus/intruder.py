"""Another master on the CAN bus is an alarm: frames only this bus may send, that it did not.

On a CANopen chain with one master, only the master sends NMT commands (COB-ID 0x000), the
SYNC (0x080), RPDOs (0x200, 0x300, 0x400, 0x500 + node) and SDO *downloads* (writes: client
command specifier 0, 1 or 6 on 0x600 + node). A CAN interface does not receive its own
frames (python-can's ``receive_own_messages`` is off, for SocketCAN as for our ``virtual``
and ``zenoh`` interfaces), so every such frame that reaches this bus was sent by someone else:
:class:`IntruderWatch` listens through the bus's own canopen network and raises an alarm
(:meth:`~.executor.ActuatorBus.alarm`: a smooth stop, ``fault``, the CAN id named on
``bus/status``) once per COB-ID until the bus is out of fault again.

What is not such a frame: the simulator's (TPDOs, EMCY, heartbeats, SDO responses on 0x580 +
node, LSS responses), discovery's (LSS on 0x7E5, SDO uploads: command specifier 2 and 3, and
aborts). This holds in plain mode too; secure mode adds that no one without the CAN role may
put on the ``can`` key at all (docs/security.md), so there the alarm means a compromised
holder of that role.
"""

from __future__ import annotations

import threading
from typing import TYPE_CHECKING

from common.canbus.objects import COB_RPDO1, COB_RPDO2, COB_SYNC

if TYPE_CHECKING:
    from services.actuator_bus.executor import ActuatorBus

__all__ = ["COB_NMT", "IntruderWatch", "master_frame"]

COB_NMT = 0x000
_COB_RPDO3, _COB_RPDO4 = 0x400, 0x500
_COB_SDO_RX = 0x600
_RPDOS = ((COB_RPDO1, "RPDO1"), (COB_RPDO2, "RPDO2"), (_COB_RPDO3, "RPDO3"), (_COB_RPDO4, "RPDO4"))
#: client command specifiers of an SDO request that writes (download segment, initiate
#: download, block download); 2 and 3 are uploads (reads), 4 an abort
_SDO_WRITES = frozenset({0, 1, 6})


def master_frame(can_id: int, data: bytes | bytearray) -> str | None:
    """What a frame only the master may send is (``"SYNC"``, ``"RPDO1 to node 3"``, ...), or
    None if anyone may send it."""
    if can_id == COB_NMT:
        command = f" 0x{data[0]:02X}" if data else ""
        target = f" to node {data[1]}" if len(data) > 1 and data[1] else " to all nodes"
        return f"NMT command{command}{target}"
    if can_id == COB_SYNC:
        return "SYNC"
    for base, name in _RPDOS:
        if base < can_id <= base + 127:
            return f"{name} to node {can_id - base}"
    if _COB_SDO_RX < can_id <= _COB_SDO_RX + 127 and data and data[0] >> 5 in _SDO_WRITES:
        return f"SDO download to node {can_id - _COB_SDO_RX}"
    return None


class IntruderWatch:
    """Subscribes to every COB-ID of :func:`master_frame` on ``bus``'s canopen network."""

    def __init__(self, bus: ActuatorBus) -> None:
        self.bus = bus
        self.network = bus.drives.network
        self._lock = threading.Lock()
        self._reported: set[int] = set()
        self.frames = 0  # frames of another master seen, reported or not
        ids = [COB_NMT, COB_SYNC]
        ids += [base + node for base, _ in _RPDOS for node in range(1, 128)]
        ids += [_COB_SDO_RX + node for node in range(1, 128)]
        self._ids = ids
        for cob_id in ids:
            self.network.subscribe(cob_id, self._on_frame)

    def close(self) -> None:
        for cob_id in self._ids:
            self.network.unsubscribe(cob_id, self._on_frame)

    def _on_frame(self, can_id: int, data: bytearray, timestamp: float) -> None:
        what = master_frame(can_id, data)
        if what is None:
            return
        self.bus.foreign_frame()
        with self._lock:
            self.frames += 1
            if self.bus.state != "fault":
                self._reported.clear()  # out of fault since: a new intrusion is a new alarm
            if can_id in self._reported:
                return
            self._reported.add(can_id)
        self.bus.alarm(
            f"another master on the CAN bus: {what} (CAN id 0x{can_id:03X}) that this bus did "
            f"not send"
        )
