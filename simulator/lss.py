"""LSS slave (CiA 305) of a simulated joint module; canopen's ``LocalNode`` does not answer LSS.

Two moirs rules on top of CiA 305 (docs/can-protocol.md §LSS):

- A module with an active node id takes part in LSS only in NMT Stopped. That is what makes
  *switch state global* safe on our chain: the configured modules upstream ignore it, so only
  the one unconfigured module behind them enters the configuration state. A master that wants
  to re-address a chain stops it first.
- Leaving the configuration state with a valid pending id while the active id is 0xFF
  activates it (the module boots with it), which closes the module's downstream bus switch.
"""

from __future__ import annotations

import logging
import struct
from collections.abc import Callable

from common.canbus.objects import (
    CS_CONFIGURE_NODE_ID,
    CS_IDENTIFY_NON_CONFIGURED_REMOTE_SLAVE,
    CS_IDENTIFY_NON_CONFIGURED_SLAVE,
    CS_INQUIRE_NODE_ID,
    CS_INQUIRE_SERIAL_NUMBER,
    CS_INQUIRE_VENDOR_ID,
    CS_STORE_CONFIGURATION,
    CS_SWITCH_STATE_GLOBAL,
    LSS_CONFIGURATION_STATE,
    LSS_WAITING_STATE,
    NODE_ID_UNCONFIGURED,
    ModuleIdentity,
)

__all__ = ["LssSlave"]

log = logging.getLogger("moirs.sim.lss")

_CS_CONFIGURE_BIT_TIMING = 0x13
_CS_SELECTIVE_FIRST, _CS_SELECTIVE_LAST, _CS_SELECTIVE_RESPONSE = 0x40, 0x43, 0x44
_CS_IDENTIFY_FIRST, _CS_IDENTIFY_LAST, _CS_IDENTIFY_SLAVE = 0x46, 0x4B, 0x4F
_ERROR_NONE, _ERROR_OUT_OF_RANGE, _ERROR_NOT_SUPPORTED = 0, 1, 1


def _collect(parts: list[int], index: int, value: int, count: int) -> bool:
    """Add the ``index``-th (0-based) of ``count`` consecutive LSS values; True once all are in.

    A value out of order drops what was collected; it starts a new collection if it is the first.
    """
    if index != len(parts):
        parts.clear()
        if index != 0:
            return False
    parts.append(value)
    return len(parts) == count


class LssSlave:
    """The LSS state machine of one module; ``send(data)`` transmits an 8-byte reply on 0x7E4."""

    def __init__(
        self,
        identity: ModuleIdentity,
        send: Callable[[bytes], None],
        activate: Callable[[int], None],
        takes_part: Callable[[], bool],
    ) -> None:
        self.identity = identity
        self._send = send
        self._activate = activate
        self._takes_part = takes_part
        self.state = LSS_WAITING_STATE
        self.active_node_id = NODE_ID_UNCONFIGURED
        self.pending_node_id = NODE_ID_UNCONFIGURED
        self._selective: list[int] = []
        self._identify: list[int] = []

    @property
    def address(self) -> tuple[int, int, int, int]:
        i = self.identity
        return (i.vendor_id, i.product_code, i.revision_number, i.serial_number)

    def reset(self) -> None:
        """Power-up: no node id, waiting state (node ids are volatile: nothing is stored)."""
        self.state = LSS_WAITING_STATE
        self.active_node_id = self.pending_node_id = NODE_ID_UNCONFIGURED
        self._selective.clear()
        self._identify.clear()

    def _reply(self, cs: int, *payload: int, fmt: str = "") -> None:
        data = bytearray(8)
        data[0] = cs
        if fmt:
            struct.pack_into("<" + fmt, data, 1, *payload)
        self._send(bytes(data))

    def on_request(self, data: bytes) -> None:
        """Handle one master request (COB-ID 0x7E5); malformed requests are ignored, as on a bus."""
        if len(data) < 1:
            log.debug("ignored an empty LSS request")
            return
        if self.active_node_id != NODE_ID_UNCONFIGURED and not self._takes_part():
            return
        data = bytes(data).ljust(8, b"\0")
        cs = data[0]
        if cs == CS_SWITCH_STATE_GLOBAL:
            self._switch(data[1])
        elif _CS_SELECTIVE_FIRST <= cs <= _CS_SELECTIVE_LAST:
            self._switch_selective(cs, struct.unpack_from("<I", data, 1)[0])
        elif _CS_IDENTIFY_FIRST <= cs <= _CS_IDENTIFY_LAST:
            self._identify_remote(cs, struct.unpack_from("<I", data, 1)[0])
        elif cs == CS_IDENTIFY_NON_CONFIGURED_REMOTE_SLAVE:
            if self.active_node_id == NODE_ID_UNCONFIGURED:
                self._reply(CS_IDENTIFY_NON_CONFIGURED_SLAVE)
        elif self.state == LSS_CONFIGURATION_STATE:
            self._configuration_request(cs, data)

    def _configuration_request(self, cs: int, data: bytes) -> None:
        if cs == CS_CONFIGURE_NODE_ID:
            node_id = data[1]
            ok = 1 <= node_id <= 127 or node_id == NODE_ID_UNCONFIGURED
            if ok:
                self.pending_node_id = node_id
            self._reply(cs, _ERROR_NONE if ok else _ERROR_OUT_OF_RANGE, 0, fmt="BB")
        elif cs in (_CS_CONFIGURE_BIT_TIMING, CS_STORE_CONFIGURATION):
            self._reply(cs, _ERROR_NOT_SUPPORTED, 0, fmt="BB")
        elif CS_INQUIRE_VENDOR_ID <= cs <= CS_INQUIRE_SERIAL_NUMBER:
            self._reply(cs, self.address[cs - CS_INQUIRE_VENDOR_ID], fmt="I")
        elif cs == CS_INQUIRE_NODE_ID:
            self._reply(cs, self.active_node_id, fmt="B")

    def _switch(self, mode: int) -> None:
        if mode == LSS_CONFIGURATION_STATE:
            self.state = LSS_CONFIGURATION_STATE
        elif mode == LSS_WAITING_STATE:
            was_configuring = self.state == LSS_CONFIGURATION_STATE
            self.state = LSS_WAITING_STATE
            if (
                was_configuring
                and self.active_node_id == NODE_ID_UNCONFIGURED
                and self.pending_node_id != NODE_ID_UNCONFIGURED
            ):
                self.active_node_id = self.pending_node_id
                self._activate(self.active_node_id)

    def _switch_selective(self, cs: int, value: int) -> None:
        if _collect(self._selective, cs - _CS_SELECTIVE_FIRST, value, 4):
            if tuple(self._selective) == self.address:
                self.state = LSS_CONFIGURATION_STATE
                self._reply(_CS_SELECTIVE_RESPONSE)
            self._selective.clear()

    def _identify_remote(self, cs: int, value: int) -> None:
        if _collect(self._identify, cs - _CS_IDENTIFY_FIRST, value, 6):
            vendor, product, rev_lo, rev_hi, ser_lo, ser_hi = self._identify
            _, _, rev, serial = self.address
            if (
                (vendor, product) == self.address[:2]
                and rev_lo <= rev <= rev_hi
                and (ser_lo <= serial <= ser_hi)
            ):
                self._reply(_CS_IDENTIFY_SLAVE)
            self._identify.clear()
