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
    #: ... and this many when every module is quiet (module 1 gone, or everyone starved)
    ALL_QUIET_PERIODS = 4.0
    PING_TRIES = 3
    #: an SDO answer this recent counts as proof that a module still has its id
    CONFIRMED_NS = 20_000_000
    #: after an activation of node id n, seconds during which n counts as taken even if the
    #: module has not answered yet (a starved path); its id is not given to anyone else
    ACTIVATION_PATIENCE_S = 1.0
    #: the same after an id that no module confirmed and that we took back: only a lost
    #: take-back frame can have activated it, and its heartbeat would come within a period
    RELEASED_PATIENCE_S = 0.25
    #: a module heard within this many heartbeat periods still has its id
    HEARD_PERIODS = 3
    #: each SDO retry of reading a module just addressed waits this much longer, up to the cap
    SDO_BACKOFF = 2.0
    MAX_SDO_TIMEOUT = 0.16
    #: more rounds of those tries for a field of a module whose heartbeat is still heard
    ALIVE_READ_ROUNDS = 3

    def __init__(self, network: canopen.Network, lss: LssMaster | None = None) -> None:
        self.network = network
        self.lss = lss or LssMaster(network)
        self.modules: list[DetectedModule] = []
        self.malformed = 0
        #: why :meth:`lost_position` last found a module gone, in words
        self.last_loss = ""
        self._od = build_object_dictionary()
        self._nodes: dict[int, canopen.RemoteNode] = {}
        self._heard: dict[int, int] = {}  # node id -> monotonic ns of its last heartbeat
        # node id -> receive timestamp (s, the CAN interface's clock) of its last heartbeat,
        # and the newest of any node: silence between frames, which CPU starvation keeps
        self._heard_ts: dict[int, float] = {}
        self._newest_ts = 0.0
        self._newest_ns = 0
        self._since: dict[int, int] = {}  # node id -> monotonic ns it was detected or pinged
        # node id -> monotonic ns until which our last activation counts as taken
        self._activated: dict[int, int] = {}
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

    def may_exist(self, node_id: int) -> bool:
        """Might a module have ``node_id`` already? Then no other module may be given it.

        Yes if its heartbeat (or boot-up) came within :attr:`HEARD_PERIODS`, or we activated
        the id less than :attr:`ACTIVATION_PATIENCE_S` ago: its module may just be slow to
        answer. Asked after a probe's answer, this is exact on an ordered bus: a module that
        took the id sent its boot-up before the module behind it could be reached at all.
        """
        if self.heard_recently(node_id, self._heard_window_ns):
            return True
        return time.monotonic_ns() < self._activated.get(node_id, 0)

    @property
    def _heard_window_ns(self) -> int:
        return self.HEARD_PERIODS * DEFAULT_HEARTBEAT_MS * 1_000_000

    def unknown_alive(self) -> list[int]:
        """Node ids that may be held by a module not in :attr:`modules` (heard or activated
        recently). While there is one, the module answering an LSS probe is behind it, not
        after the last detected module: no id may be given."""
        now = time.monotonic_ns()
        known = {m.node_id for m in self.modules}
        with self._heard_lock:
            heard = {n for n, t in self._heard.items() if now - t < self._heard_window_ns}
        pending = {n for n, until in self._activated.items() if now < until}
        return sorted((heard | pending) - known)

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
        backoff: bool = False,
    ) -> int | None:
        node = self._remote(node_id)
        for attempt in range(tries):
            if attempt and before_retry is not None:
                before_retry()
            node.sdo.RESPONSE_TIMEOUT = (
                min(self.SDO_TIMEOUT * self.SDO_BACKOFF**attempt, self.MAX_SDO_TIMEOUT)
                if backoff
                else self.SDO_TIMEOUT
            )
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
        *,
        backoff: bool = False,
    ) -> DetectedModule | None:
        """Identity and descriptor of ``node_id``; None if it does not answer ``tries`` times.

        ``backoff``: the module is known to be there (we just gave it its id), so each retry
        waits longer rather than concluding it is gone.
        """
        vendor = self._read(node_id, IDENTITY, IDENTITY_VENDOR_ID, tries, before_retry, backoff)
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
            # It answered once: it is there, so a slow answer is waited for, not given up on,
            # as long as its heartbeat says it is alive (a starved simulator, a busy master).
            value = self._read(node_id, index, sub, self.SDO_TRIES, backoff=True)
            for _ in range(self.ALIVE_READ_ROUNDS):
                if value is not None or not self.heard_recently(node_id, self._heard_window_ns):
                    break
                value = self._read(node_id, index, sub, self.SDO_TRIES, backoff=True)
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
        taken = self.may_exist(node_id)
        if self._addressed_scan or taken:
            # An unconfigured module answering the probe makes an addressed one unlikely.
            unconfigured = not taken and self.lss.probe_unconfigured(tries=1)
            activated = time.monotonic_ns() < self._activated.get(node_id, 0)
            module = self.read_module(
                position,
                node_id,
                2 if unconfigured or (taken and not activated) else self.SDO_TRIES,
                backoff=activated,
            )
            if module is None:
                self._addressed_scan = False
        if module is None:
            if not unconfigured and not self.lss.probe_unconfigured(tries=lss_tries):
                return None
            # Asked after the probe's answer: a boot-up of node_id sent before it has been
            # heard by now. If the id is (or may be) taken, the module that answered is the
            # one *behind* its holder; giving it the id would skip a module.
            unknown = self.unknown_alive()
            if unknown:
                log.info(
                    "node(s) %s alive but not read yet: not addressing the module behind them",
                    ", ".join(map(str, unknown)),
                )
                return None
            if not self._last_still_addressed():
                return None
            if not self.lss.assign_node_id(node_id, tries=self.SDO_TRIES):
                self._taken(node_id, self.RELEASED_PATIENCE_S)
                log.warning("an unconfigured module answered the probe but not node id %d", node_id)
                return None
            self._taken(node_id, self.ACTIVATION_PATIENCE_S)
            module = self.read_module(
                position, node_id, self.SDO_TRIES, before_retry=self.lss.activate, backoff=True
            )
            if module is None:
                log.warning("node %d took its id but does not answer SDO (yet)", node_id)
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

    def _taken(self, node_id: int, patience_s: float) -> None:
        self._activated[node_id] = time.monotonic_ns() + int(patience_s * 1e9)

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
        # With backoff (20, 40, 80 ms): a chain busy with a motion answers SDO late, and
        # without it a module plugged mid-motion waited 1.5-6 s for three 20 ms tries to pass.
        if self._read(last, IDENTITY, IDENTITY_VENDOR_ID, self.PING_TRIES, backoff=True) is None:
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
            all_quiet_ns = now_ns - max(self._newest_ns, self._since.get(node_id, 0))
            if all_quiet_ns > period_ns:
                # Nobody's heartbeat came: module 1 and the whole chain may be gone, or this
                # process or the modules' were starved of CPU (a simulator on a busy box went
                # 130-200 ms without a frame, and discovery published an empty chain). With no
                # other node to measure against, only a longer silence by our clock tells.
                return all_quiet_ns > self.ALL_QUIET_PERIODS * module.heartbeat_ms * 1_000_000
            last_ts = self._heard_ts.get(node_id)
            return last_ts is None or (self._newest_ts - last_ts) * 1e9 > period_ns

    def quiet_deadline_ns(self) -> int | None:
        """The first moment (monotonic ns) a module's heartbeat can have gone quiet: before
        it, :meth:`lost_position` finds nothing. None without modules."""
        with self._heard_lock:
            return min(
                (
                    max(self._heard.get(m.node_id, 0), self._since.get(m.node_id, 0))
                    + int(self.SILENCE_FACTOR * m.heartbeat_ms * 1_000_000)
                    + 1
                    for m in self.modules
                ),
                default=None,
            )

    def silence_s(self, node_id: int) -> float:
        """Seconds since ``node_id``'s last heartbeat (or its detection, if none came)."""
        with self._heard_lock:
            last = max(self._heard.get(node_id, 0), self._since.get(node_id, 0))
        return (time.monotonic_ns() - last) / 1e9

    def lost_position(self) -> int | None:
        """The first position whose module went quiet and does not answer a ping, if any."""
        now = time.monotonic_ns()
        for module in self.modules:
            if not self._quiet(module, now):
                continue
            silence_s = self.silence_s(module.node_id)
            if self._read(module.node_id, IDENTITY, IDENTITY_VENDOR_ID, self.PING_TRIES) is None:
                if not self._quiet(module, time.monotonic_ns()):
                    # Its heartbeat came while we pinged: this process was slow, not the module.
                    log.warning("node %d: heartbeat late, ping unanswered; kept", module.node_id)
                    continue
                self.last_loss = f"no heartbeat for {silence_s:.2f} s, no SDO answer"
                return module.position
            log.warning("node %d answers SDO but its heartbeat is silent", module.node_id)
            self._since[module.node_id] = time.monotonic_ns()
        return None

    def cut(self, position: int) -> list[DetectedModule]:
        """Forget the modules from ``position`` on; returns them."""
        removed = self.modules[position - 1 :]
        del self.modules[position - 1 :]
        # Their heartbeats are kept: a module cut by mistake (a starved ping) still holds its
        # id, and :meth:`unknown_alive` keeps LSS away until it is read again or goes quiet.
        for module in removed:
            self._activated.pop(module.node_id, None)
        for module in removed:
            log.info("module %d (node %d) is gone", module.position, module.node_id)
        return removed
