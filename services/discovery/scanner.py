"""The bus side of discovery: find the modules in chain order and watch that they stay.

:class:`ChainScanner` holds the detected chain. :meth:`ChainScanner.extend` finds the module
after the last one: first over SDO (a module that already has the next id, e.g. after a restart
of discovery), then over LSS (an unconfigured module, reachable because every module before it
has an id). :meth:`ChainScanner.check_heartbeats` pings a module whose heartbeat went quiet and
cuts the chain where one no longer answers. Nothing here raises on a bad bus: a lost frame is a
retry, a malformed one is logged.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import canopen
from canopen.sdo.exceptions import SdoAbortedError, SdoCommunicationError

from common.canbus.objects import (
    COB_HEARTBEAT,
    DEFAULT_HEARTBEAT_MS,
    DESCRIPTOR,
    DESCRIPTOR_KIND,
    DESCRIPTOR_LINK_TYPE,
    DESCRIPTOR_PIVOT,
    DESCRIPTOR_PORT,
    DESCRIPTOR_UNIT_TYPE,
    IDENTITY,
    IDENTITY_PRODUCT_CODE,
    IDENTITY_REVISION_NUMBER,
    IDENTITY_SERIAL_NUMBER,
    IDENTITY_VENDOR_ID,
    PRODUCER_HEARTBEAT_TIME,
    VENDOR_ID,
    ModuleDescriptor,
    ModuleIdentity,
    build_object_dictionary,
    kind_of_product_code,
)
from common.fabric.exceptions import CanProtocolError
from common.model.sequence import Unit
from services.discovery.lss_master import LssMaster

__all__ = ["ChainScanner", "DetectedModule"]

log = logging.getLogger("moirs.discovery.scanner")
# canopen logs each SDO timeout as an error; probing absent ids is routine here.
logging.getLogger("canopen.sdo.client").setLevel(logging.CRITICAL)


@dataclass(frozen=True, slots=True)
class DetectedModule:
    position: int
    node_id: int
    identity: ModuleIdentity
    descriptor: ModuleDescriptor
    heartbeat_ms: int

    @property
    def unit(self) -> Unit:
        return self.descriptor.unit


class ChainScanner:
    """The detected chain on ``network``; call its methods from one thread."""

    #: seconds to wait for an SDO reply, and tries before a node id counts as absent
    SDO_TIMEOUT = 0.02
    SDO_TRIES = 4
    #: a heartbeat silent this many periods gets an SDO ping
    SILENCE_FACTOR = 1.25
    PING_TRIES = 3
    #: an SDO answer this recent counts as proof that a module still has its id
    CONFIRMED_NS = 20_000_000

    def __init__(self, network: canopen.Network, lss: LssMaster | None = None) -> None:
        self.network = network
        self.lss = lss or LssMaster(network)
        self.modules: list[DetectedModule] = []
        self.malformed = 0
        self._od = build_object_dictionary()
        self._nodes: dict[int, canopen.RemoteNode] = {}
        self._heard: dict[int, int] = {}  # node id -> monotonic ns of its last heartbeat
        # node id -> receive timestamp (s, the CAN interface's clock) of its last heartbeat,
        # and the newest of any node: silence between frames, which CPU starvation keeps
        self._heard_ts: dict[int, float] = {}
        self._newest_ts = 0.0
        self._newest_ns = 0
        self._since: dict[int, int] = {}  # node id -> monotonic ns it was detected or pinged
        self._heard_lock = threading.Lock()
        self._addressed_scan = True  # until an SDO probe fails, expect already-addressed ids
        for node_id in range(1, 128):
            network.subscribe(COB_HEARTBEAT + node_id, self._on_heartbeat)

    def close(self) -> None:
        for node_id in range(1, 128):
            self.network.unsubscribe(COB_HEARTBEAT + node_id, self._on_heartbeat)
        self.lss.close()

    # -- heartbeats ---------------------------------------------------------------------------
    def _on_heartbeat(self, can_id: int, data: bytearray, timestamp: float) -> None:
        if len(data) != 1:
            self.malformed += 1
            log.warning("ignored a heartbeat of %d bytes on 0x%03X (expected 1)", len(data), can_id)
            return
        node_id = can_id - COB_HEARTBEAT
        with self._heard_lock:
            self._heard[node_id] = self._newest_ns = time.monotonic_ns()
            self._heard_ts[node_id] = timestamp
            self._newest_ts = max(self._newest_ts, timestamp)
        if data[0] == 0 and any(m.node_id == node_id for m in self.modules):
            log.info("node %d sent a boot-up: it restarted and kept its id", node_id)

    def heard_recently(self, node_id: int, within_ns: int) -> bool:
        with self._heard_lock:
            last = self._heard.get(node_id)
        return last is not None and time.monotonic_ns() - last < within_ns

    # -- SDO ------------------------------------------------------------------------------------
    def _remote(self, node_id: int) -> canopen.RemoteNode:
        node = self._nodes.get(node_id)
        if node is None:
            node = canopen.RemoteNode(node_id, self._od)
            node.sdo.RESPONSE_TIMEOUT = self.SDO_TIMEOUT
            node.sdo.MAX_RETRIES = 1  # our loop retries, and can resend the LSS activation
            self.network.add_node(node)
            self._nodes[node_id] = node
        return node

    def _read(
        self,
        node_id: int,
        index: int,
        sub: int | None,
        tries: int,
        before_retry: Callable[[], None] | None = None,
    ) -> int | None:
        node = self._remote(node_id)
        for attempt in range(tries):
            if attempt and before_retry is not None:
                before_retry()
            try:
                var = node.sdo[index] if sub is None else node.sdo[index][sub]
                return int(var.raw)
            except SdoAbortedError as exc:
                raise CanProtocolError(
                    f"node {node_id} refused to read 0x{index:04X}:{sub or 0}: {exc}"
                ) from None
            except SdoCommunicationError as exc:
                log.debug("node %d 0x%04X:%s try %d: %s", node_id, index, sub, attempt + 1, exc)
            except Exception as exc:  # a malformed reply; treat it as lost
                self.malformed += 1
                log.warning("node %d sent a malformed SDO reply: %s", node_id, exc)
        return None

    def read_module(
        self,
        position: int,
        node_id: int,
        tries: int,
        before_retry: Callable[[], None] | None = None,
    ) -> DetectedModule | None:
        """Identity and descriptor of ``node_id``; None if it does not answer ``tries`` times."""
        vendor = self._read(node_id, IDENTITY, IDENTITY_VENDOR_ID, tries, before_retry)
        if vendor is None:
            return None
        if vendor != VENDOR_ID:
            raise CanProtocolError(
                f"node {node_id} has vendor id 0x{vendor:08X}, not a moirs module "
                f"(expected 0x{VENDOR_ID:08X})"
            )
        values = {}
        for name, index, sub in (
            ("product", IDENTITY, IDENTITY_PRODUCT_CODE),
            ("revision", IDENTITY, IDENTITY_REVISION_NUMBER),
            ("serial", IDENTITY, IDENTITY_SERIAL_NUMBER),
            ("kind", DESCRIPTOR, DESCRIPTOR_KIND),
            ("unit", DESCRIPTOR, DESCRIPTOR_UNIT_TYPE),
            ("pivot", DESCRIPTOR, DESCRIPTOR_PIVOT),
            ("port", DESCRIPTOR, DESCRIPTOR_PORT),
            ("link", DESCRIPTOR, DESCRIPTOR_LINK_TYPE),
            ("heartbeat", PRODUCER_HEARTBEAT_TIME, None),
        ):
            value = self._read(node_id, index, sub, self.SDO_TRIES)
            if value is None:
                log.warning("node %d stopped answering while its %s was read", node_id, name)
                return None
            values[name] = value
        kind = kind_of_product_code(values["product"])
        if chr(values["kind"]) != kind:
            raise CanProtocolError(
                f"node {node_id}: descriptor kind {chr(values['kind'])!r} contradicts product "
                f"code 0x{values['product']:08X} ({kind})"
            )
        if not 1 <= values["unit"] <= 4:
            raise CanProtocolError(f"node {node_id}: unit type {values['unit']} (expected 1..4)")
        heartbeat_ms = values["heartbeat"]
        if heartbeat_ms == 0:
            self._remote(node_id).sdo[PRODUCER_HEARTBEAT_TIME].raw = DEFAULT_HEARTBEAT_MS
            heartbeat_ms = DEFAULT_HEARTBEAT_MS
        identity = ModuleIdentity(vendor, values["product"], values["revision"], values["serial"])
        descriptor = ModuleDescriptor(
            kind, values["unit"], values["pivot"], values["port"], values["link"]
        )
        self._since[node_id] = time.monotonic_ns()
        return DetectedModule(position, node_id, identity, descriptor, heartbeat_ms)

    # -- the chain ----------------------------------------------------------------------------
    def extend(self, *, lss_tries: int | None = None) -> DetectedModule | None:
        """Find the module after the last detected one, give it its id; None if there is none."""
        position = len(self.modules) + 1
        node_id = position  # the actuator address is the joint number (design.md §4)
        if node_id > 127:
            return None
        module = None
        unconfigured: bool | None = None
        hb_window = 3 * DEFAULT_HEARTBEAT_MS * 1_000_000
        if self._addressed_scan or self.heard_recently(node_id, hb_window):
            # An unconfigured module answering the probe makes an addressed one unlikely.
            unconfigured = self.lss.probe_unconfigured(tries=1)
            module = self.read_module(position, node_id, 2 if unconfigured else self.SDO_TRIES)
            if module is None:
                self._addressed_scan = False
        if module is None:
            if not unconfigured and not self.lss.probe_unconfigured(tries=lss_tries):
                return None
            if not self._last_still_addressed():
                return None
            if not self.lss.assign_node_id(node_id, tries=self.SDO_TRIES):
                log.warning("an unconfigured module answered the probe but not node id %d", node_id)
                return None
            module = self.read_module(
                position, node_id, self.SDO_TRIES, before_retry=self.lss.activate
            )
            if module is None:
                log.warning("node %d took its id but does not answer SDO", node_id)
                return None
        self.modules.append(module)
        log.info(
            "module %d: node %d %s serial %s",
            position,
            node_id,
            module.unit,
            module.identity.serial,
        )
        return module

    def _last_still_addressed(self) -> bool:
        """Does the last detected module still answer? Only then is the unconfigured one next.

        A module that lost its id (a power glitch) opens its switch, so the last module goes
        quiet too, and the module answering the probe is an upstream one: giving it the next
        id would break the chain order. The heartbeat check then cuts the chain instead.
        """
        if not self.modules:
            return True
        last = self.modules[-1].node_id
        if time.monotonic_ns() - self._since.get(last, 0) < self.CONFIRMED_NS:
            return True
        if self._read(last, IDENTITY, IDENTITY_VENDOR_ID, self.PING_TRIES) is None:
            log.info("node %d does not answer: not addressing the module after it", last)
            return False
        self._since[last] = time.monotonic_ns()
        return True

    def _quiet(self, module: DetectedModule, now_ns: int) -> bool:
        """Has ``module``'s heartbeat gone quiet? Measured against the newest heartbeat of the
        others (receive timestamps), so a starved process reading its frames late sees no
        silence; when every module is quiet (module 1 gone), by our own clock."""
        period_ns = self.SILENCE_FACTOR * module.heartbeat_ms * 1_000_000
        node_id = module.node_id
        with self._heard_lock:
            last = max(self._heard.get(node_id, 0), self._since.get(node_id, 0))
            if now_ns - last <= period_ns:
                return False
            if now_ns - max(self._newest_ns, self._since.get(node_id, 0)) > period_ns:
                return True  # nobody's heartbeat came: the whole chain may be gone
            last_ts = self._heard_ts.get(node_id)
            return last_ts is None or (self._newest_ts - last_ts) * 1e9 > period_ns

    def lost_position(self) -> int | None:
        """The first position whose module went quiet and does not answer a ping, if any."""
        now = time.monotonic_ns()
        for module in self.modules:
            if not self._quiet(module, now):
                continue
            if self._read(module.node_id, IDENTITY, IDENTITY_VENDOR_ID, self.PING_TRIES) is None:
                return module.position
            log.warning("node %d answers SDO but its heartbeat is silent", module.node_id)
            self._since[module.node_id] = time.monotonic_ns()
        return None

    def cut(self, position: int) -> list[DetectedModule]:
        """Forget the modules from ``position`` on; returns them."""
        removed = self.modules[position - 1 :]
        del self.modules[position - 1 :]
        for module in removed:
            log.info("module %d (node %d) is gone", module.position, module.node_id)
        return removed
