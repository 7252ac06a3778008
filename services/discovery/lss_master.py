"""LSS master (CiA 305) for a chain with bus switches, with the retries a lossy bus needs.

canopen's ``LssMaster`` waits 0.5 s per request, does not retry and sleeps 0.2 s between
address frames; on our chain only one unconfigured module is reachable at a time, so we need
neither fastscan nor selective switching (docs/can-protocol.md §LSS). Every request here is
safe to repeat: a lost request or reply costs one timeout, never a wrong id.

Only *switch state global: waiting* changes the chain: the module in the configuration state
activates its pending id there, closes its switch and so makes the module behind it reachable.
So the master sends it only after the module confirmed the id, or after it took the id back
(*configure node id 0xFF*) when no confirmation came: a reply that is merely late must not
leave a module with an id the master does not know about, or the next request would reach
the module behind it. Each retry waits twice as long as the one before, so a slow path (a
starved process, a loaded router) costs time, never an id.
"""

from __future__ import annotations

import logging
import queue
import threading

import canopen

from common.canbus.objects import (
    COB_LSS_RX,
    COB_LSS_TX,
    CS_CONFIGURE_NODE_ID,
    CS_IDENTIFY_NON_CONFIGURED_REMOTE_SLAVE,
    CS_IDENTIFY_NON_CONFIGURED_SLAVE,
    CS_SWITCH_STATE_GLOBAL,
    LSS_CONFIGURATION_STATE,
    LSS_WAITING_STATE,
    NODE_ID_UNCONFIGURED,
)
from common.fabric.exceptions import CanProtocolError

__all__ = ["LssMaster"]

log = logging.getLogger("moirs.discovery.lss")


class LssMaster:
    """Node-id assignment on ``network`` (a connected canopen Network)."""

    #: seconds to wait for an LSS reply; slaves answer within a millisecond on a real bus
    RESPONSE_TIMEOUT = 0.01
    #: each retry of an exchange waits this much longer than the one before, up to the cap
    BACKOFF = 2.0
    MAX_RESPONSE_TIMEOUT = 0.16
    #: requests per exchange before the master concludes nobody is there
    TRIES = 3

    def __init__(self, network: canopen.Network) -> None:
        self.network = network
        self._replies: queue.Queue[bytes] = queue.Queue()
        self._lock = threading.Lock()
        self.malformed = 0
        network.subscribe(COB_LSS_RX, self._on_reply)

    def close(self) -> None:
        self.network.unsubscribe(COB_LSS_RX, self._on_reply)

    def _on_reply(self, can_id: int, data: bytearray, timestamp: float) -> None:
        if len(data) != 8:
            self.malformed += 1
            log.warning(
                "ignored an LSS reply of %d bytes (expected 8): %s", len(data), bytes(data).hex()
            )
            return
        self._replies.put(bytes(data))

    def _send(self, cs: int, *payload: int) -> None:
        frame = bytearray(8)
        frame[0] = cs
        frame[1 : 1 + len(payload)] = bytes(payload)
        try:
            self.network.send_message(COB_LSS_TX, bytes(frame))
        except Exception as exc:  # a bus error is a lost frame: the caller's retry covers it
            log.warning("LSS send failed: %s", exc)

    def _drain(self) -> None:
        while True:
            try:
                self._replies.get_nowait()
            except queue.Empty:
                return

    def _timeout(self, attempt: int) -> float:
        return min(self.RESPONSE_TIMEOUT * self.BACKOFF**attempt, self.MAX_RESPONSE_TIMEOUT)

    def _wait_for(self, cs: int, timeout: float | None = None) -> bytes | None:
        # Late replies to earlier tries arrive too; skip those with another command specifier.
        try:
            while True:
                reply = self._replies.get(timeout=timeout or self.RESPONSE_TIMEOUT)
                if reply[0] == cs:
                    return reply
        except queue.Empty:
            return None

    def _late(self, cs: int) -> bool:
        """Drain the queue; True if it held a (late) reply with command specifier ``cs``."""
        found = False
        while True:
            try:
                found = self._replies.get_nowait()[0] == cs or found
            except queue.Empty:
                return found

    def switch_state_global(self, mode: int) -> None:
        self._send(CS_SWITCH_STATE_GLOBAL, mode)

    def probe_unconfigured(self, tries: int | None = None) -> bool:
        """Is an unconfigured module reachable? (identify non-configured remote slave)"""
        with self._lock:
            # A late answer to the last probe still says an unconfigured module is reachable
            # (or was: the id assignment that follows finds out, and changes nothing if not).
            if self._late(CS_IDENTIFY_NON_CONFIGURED_SLAVE):
                return True
            for attempt in range(tries or self.TRIES):
                self._send(CS_IDENTIFY_NON_CONFIGURED_REMOTE_SLAVE)
                if self._wait_for(CS_IDENTIFY_NON_CONFIGURED_SLAVE, self._timeout(attempt)):
                    return True
            return False

    def assign_node_id(self, node_id: int, tries: int | None = None) -> bool:
        """Give ``node_id`` to the one reachable unconfigured module and activate it.

        False if no module confirmed the id; the id is then taken back before the master
        leaves the configuration state, so nobody activates it. The module boots with the id
        when it leaves the configuration state; if that frame is lost, :meth:`activate` sends
        it again.
        """
        if not 1 <= node_id <= 127:
            raise CanProtocolError(f"node id {node_id} is out of range (expected 1..127)")
        with self._lock:
            self._drain()
            for attempt in range(tries or self.TRIES):
                self._send(CS_SWITCH_STATE_GLOBAL, LSS_CONFIGURATION_STATE)
                self._send(CS_CONFIGURE_NODE_ID, node_id)
                reply = self._wait_for(CS_CONFIGURE_NODE_ID, self._timeout(attempt))
                if reply is None:
                    continue
                if reply[1] != 0:
                    self._release()
                    raise CanProtocolError(
                        f"module refused node id {node_id}: LSS error code {reply[1]}"
                    )
                self._send(CS_SWITCH_STATE_GLOBAL, LSS_WAITING_STATE)
                return True
            # No confirmation, but the module may have taken the id and its reply be on the
            # way: take it back, then leave nobody behind in the configuration state. The bus
            # keeps the order of frames, so the module sees 0xFF before it leaves.
            self._release()
            return False

    def _release(self) -> None:
        self._send(CS_CONFIGURE_NODE_ID, NODE_ID_UNCONFIGURED)
        self._send(CS_SWITCH_STATE_GLOBAL, LSS_WAITING_STATE)

    def activate(self) -> None:
        """Send *switch state global: waiting* again (modules with an active id ignore it)."""
        self._send(CS_SWITCH_STATE_GLOBAL, LSS_WAITING_STATE)
