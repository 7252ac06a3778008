"""The CAN side of the actuator bus: bring the CiA 402 drives up, stream, listen, watch.

:class:`DriveBus` is the CANopen master of one model's drives (node ``i + 1`` is joint ``i``):

- :meth:`DriveBus.bring_up`: per node, over SDO, mode 8 (0x6060), the interpolation period
  (0x60C2), the following-error window and time-out (0x6065, 0x6066); NMT *start*; then the
  402 power state machine to *Operation enabled* (0x6040 commands, 0x6041 checked);
- :meth:`DriveBus.send_targets`, then :meth:`DriveBus.send_sync`: one RPDO1 (target position
  0x607A) per node, then the SYNC at which the drives latch them; the cycle's frames are packed
  in one numpy call and go out together (on the ``zenoh`` interface as one sample);
- TPDO1 (position, velocity) and TPDO2 (torque, statusword) fill :class:`Feedback`; once every
  node's pair of the cycle is in, ``on_feedback`` is called (it publishes the joint states).
  On the ``zenoh`` interface a cycle's TPDOs come as one sample and are unpacked in one call
  (:meth:`ZenohBus.tap`); on any other interface (socketcan) frame by frame, by the same code;
- :meth:`DriveBus.read_chain`: what the nodes say they are (0x1018, 0x2000), at bring-up;
- watchdogs: a lost node (:mod:`.watchdog`, silence measured between receive timestamps), a
  boot-up, an EMCY, a statusword in Fault or with the following-error bit: each queues a
  :class:`DriveFault`.
"""

from __future__ import annotations

import logging
import struct
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import can
import canopen
import numpy as np
from canopen.sdo.exceptions import SdoAbortedError, SdoCommunicationError

from common.canbus import cia402
from common.canbus.cia402 import State, Statusword
from common.canbus.frames import FrameBatch, send_rows
from common.canbus.functions import function_of
from common.canbus.objects import (
    COB_EMCY,
    COB_HEARTBEAT,
    COB_RPDO1,
    COB_SYNC,
    COB_TPDO1,
    COB_TPDO2,
    CONTROLWORD,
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
    INTERPOLATION_TIME_PERIOD,
    MODE_CSP,
    MODES_OF_OPERATION,
    MOTOR_RATED_TORQUE,
    POSITION_UNITS_PER_RAD,
    PRODUCER_HEARTBEAT_TIME,
    STATUSWORD,
    VELOCITY_UNITS_PER_RAD_S,
    ModuleDescriptor,
    ModuleIdentity,
)
from common.fabric.exceptions import CanProtocolError
from services.actuator_bus.limits import BusModel, DetectedDrive
from services.actuator_bus.watchdog import ALL_SILENT_S, HEARTBEAT_TIMEOUT_FACTOR, LossWatch

__all__ = [
    "ALL_SILENT_S",
    "HEARTBEAT_TIMEOUT_FACTOR",
    "DriveBus",
    "DriveFault",
    "Feedback",
    "interpolation_period",
]

log = logging.getLogger("moirs.actuator_bus.drives")

_PROBE_TIMEOUT_S = 0.1  # is there a node after the model's last one?
_PROBE_TRIES = 2
_SDO_TIMEOUT_S = 0.3  # a loaded simulator answers late
_SDO_TRIES = 6
_SDO_RETRY_S = 0.05
_STATE_MACHINE_STEPS = 8
_INT32_MAX = 2**31 - 1
# A cycle's frames packed as RECORD rows with struct, not numpy (see send_rows): RPDO1
# (id, flags 0, DLC 4, 0x607A INTEGER32, 4 pad bytes) per enabled joint, then the SYNC.
_RPDO1_ROW, _SYNC_ROW = "IBBi4x", "IBB8x"
_SYNC_ONLY = struct.pack("<" + _SYNC_ROW, COB_SYNC, 0, 0)
_CYCLE_FUNCTION = function_of(COB_SYNC, False, False)  # "pdo": SYNC and RPDOs share a key
#: DLC of TPDO1 (position, velocity) and TPDO2 (torque, statusword)
_TPDO_DLC = np.array([8, 4])
_POS_VEL = struct.Struct("<ii")
_TORQUE_STATUS = struct.Struct("<hH")


@dataclass(frozen=True, slots=True)
class DriveFault:
    """Joint ``joint`` (0-based) failed; ``lost``: it is gone from the bus, not just faulted."""

    joint: int
    reason: str
    lost: bool


class Feedback:
    """The latest TPDO values per joint, in SI units; ``stamp_ns`` of the cycle's last TPDO."""

    def __init__(self, n: int) -> None:
        self.position = np.zeros(n)
        self.velocity = np.zeros(n)
        self.effort = np.zeros(n)
        self.statusword = np.zeros(n, dtype=np.int64)
        self.stamp_ns = 0
        self.cycles = 0  # complete feedback cycles received


def interpolation_period(period_s: float) -> tuple[int, int]:
    """0x60C2 as ``(value, index)``, period = value * 10**index s, the finest with value <= 255."""
    for index in range(-6, 1):
        value = round(period_s / 10.0**index)
        if 1 <= value <= 255 and abs(value * 10.0**index - period_s) <= 0.01 * period_s:
            return value, index
    raise ValueError(
        f"interpolation period {period_s!r} s does not fit 0x60C2 (1 µs to 255 s, within 1 %)"
    )


class DriveBus:
    """CANopen master of one model's drives on ``bus`` (see the module docstring)."""

    def __init__(
        self,
        bus: can.BusABC,
        *,
        on_feedback: Callable[[Feedback], None] | None = None,
    ) -> None:
        self.network = canopen.Network(bus)
        self.network.connect()
        self.on_feedback = on_feedback
        self.model: BusModel | None = None
        self.feedback = Feedback(0)
        self.faults: list[DriveFault] = []
        self._lock = threading.Lock()
        self._nodes: dict[int, canopen.RemoteNode] = {}
        self._od = canopen.ObjectDictionary()
        self._subscribed: list[tuple[int, Callable[[int, bytearray, float], None]]] = []
        self._rated_nm = np.zeros(0)
        self.watch = LossWatch()
        self._seen = np.zeros((0, 2), dtype=bool)  # per joint: TPDO1, TPDO2 of this cycle in
        #: joints whose TPDOs complete a cycle (a lost module's are not waited for)
        self.expected = np.zeros(0, dtype=bool)
        self._reported: set[int] = set()
        self._rpdo_ids: tuple[int, ...] = ()
        #: COB-ID -> 2 * joint + (0 for TPDO1, 1 for TPDO2), -1 for the others
        self._tpdo_slot = np.full(0x800, -1, dtype=np.int64)
        self._tap: object | None = None
        #: a whole cycle as the drives send it (per node TPDO1, TPDO2): ids, DLCs, its struct
        self._cycle_layout: tuple[tuple[int, ...], tuple[int, ...], struct.Struct] | None = None
        #: the RPDOs that go with the next SYNC, and the SYNC: (packed rows, their count)
        self._cycle_rows: tuple[bytes, int] | None = None
        self._cycle_structs: dict[int, struct.Struct] = {}

    def close(self) -> None:
        self._unsubscribe()
        self.network.disconnect()

    # -- the model ----------------------------------------------------------------------------
    def _unsubscribe(self) -> None:
        for cob_id, callback in self._subscribed:
            self.network.unsubscribe(cob_id, callback)
        self._subscribed.clear()
        untap = getattr(self.network.bus, "untap", None)
        if self._tap is not None and untap is not None:
            untap(self._tap)
        self._tap = None

    def _subscribe(self, cob_id: int, callback: Callable[[int, bytearray, float], None]) -> None:
        self.network.subscribe(cob_id, callback)
        self._subscribed.append((cob_id, callback))

    def attach(self, model: BusModel) -> None:
        """Listen to ``model``'s nodes (TPDOs, EMCY, heartbeats); forget the previous model's."""
        self._unsubscribe()
        n = model.dof
        with self._lock:
            self.model = model
            self.feedback = Feedback(n)
            self.faults = []
            self._reported = set()
            self._rated_nm = np.ones(n)
            self.watch.reset(n, DEFAULT_HEARTBEAT_MS * 1_000_000)
            self._seen = np.zeros((n, 2), dtype=bool)
            self.expected = np.ones(n, dtype=bool)
            self._rpdo_ids = tuple(COB_RPDO1 + i for i in model.node_ids)
            slot = np.full(0x800, -1, dtype=np.int64)
            for j, node_id in enumerate(model.node_ids):
                slot[COB_TPDO1 + node_id], slot[COB_TPDO2 + node_id] = 2 * j, 2 * j + 1
            self._tpdo_slot = slot
            ids = tuple(c + i for i in model.node_ids for c in (COB_TPDO1, COB_TPDO2))
            self._cycle_layout = (
                ids,
                (8, 4) * n,
                struct.Struct("<" + "IBBii IBBhH4x " * n),
            )
        tpdo_ids = np.flatnonzero(self._tpdo_slot >= 0).tolist()
        tap = getattr(self.network.bus, "tap", None)
        if tap is not None:  # a cycle's TPDOs in one call, not through canopen frame by frame
            # as they arrive: they need no order with the heartbeats and EMCYs canopen's
            # notifier handles, and each sample then wakes one thread of ours, not two
            self._tap = tap(tpdo_ids, self._on_tpdo_batch, on_arrival=True)
        else:
            for cob_id in tpdo_ids:
                self._subscribe(cob_id, self._on_tpdo_frame)
        for j, node_id in enumerate(model.node_ids):
            self._node(node_id)
            self._subscribe(COB_EMCY + node_id, self._emcy_handler(j))
            self._subscribe(COB_HEARTBEAT + node_id, self._heartbeat_handler(j))

    # -- what is on the bus ---------------------------------------------------------------------
    def _node(self, node_id: int) -> canopen.RemoteNode:
        node = self._nodes.get(node_id)
        if node is None:
            node = canopen.RemoteNode(node_id, self._od)
            node.sdo.RESPONSE_TIMEOUT = _SDO_TIMEOUT_S
            self.network.add_node(node)
            self._nodes[node_id] = node
        return node

    def read_chain(self, model: BusModel) -> tuple[list[DetectedDrive], int | None]:
        """Identity (0x1018) and descriptor (0x2000) of nodes ``1..dof`` of ``model``, read over
        SDO, and the node after them if it answers too (else None). Raises CanProtocolError
        naming a node that does not answer."""
        drives = []
        for node_id in model.node_ids:
            node = self._node(node_id)

            def read(index: int, sub: int, fmt: str) -> int:
                return self._read(node, index, sub, fmt)  # noqa: B023 (called in this pass)

            identity = ModuleIdentity(
                read(IDENTITY, IDENTITY_VENDOR_ID, "<I"),
                read(IDENTITY, IDENTITY_PRODUCT_CODE, "<I"),
                read(IDENTITY, IDENTITY_REVISION_NUMBER, "<I"),
                read(IDENTITY, IDENTITY_SERIAL_NUMBER, "<I"),
            )
            descriptor = ModuleDescriptor(
                chr(read(DESCRIPTOR, DESCRIPTOR_KIND, "<B")),
                read(DESCRIPTOR, DESCRIPTOR_UNIT_TYPE, "<B"),
                read(DESCRIPTOR, DESCRIPTOR_PIVOT, "<i"),
                read(DESCRIPTOR, DESCRIPTOR_PORT, "<i"),
                read(DESCRIPTOR, DESCRIPTOR_LINK_TYPE, "<B"),
            )
            drives.append(DetectedDrive(node_id, identity, descriptor))
        extra = max(model.node_ids, default=0) + 1
        return drives, (extra if extra <= 127 and self._answers(extra) else None)

    def _read(self, node: canopen.RemoteNode, index: int, sub: int, fmt: str) -> int:
        where = f"node {node.id}: read 0x{index:04X}:{sub}"
        data = self._sdo_on(node, where, lambda n: n.sdo.upload(index, sub))
        assert isinstance(data, bytes | bytearray)
        return int(struct.unpack_from(fmt, data)[0])

    def _answers(self, node_id: int) -> bool:
        node = self._node(node_id)
        saved = node.sdo.RESPONSE_TIMEOUT
        node.sdo.RESPONSE_TIMEOUT = _PROBE_TIMEOUT_S
        try:
            for _ in range(_PROBE_TRIES):
                while not node.sdo.responses.empty():
                    node.sdo.responses.get_nowait()
                try:
                    node.sdo.upload(IDENTITY, IDENTITY_VENDOR_ID)
                    return True
                except SdoAbortedError:
                    return True  # it answered, if only to refuse
                except SdoCommunicationError:
                    continue
            return False
        finally:
            node.sdo.RESPONSE_TIMEOUT = saved

    # -- bring-up -----------------------------------------------------------------------------
    def _sdo(self, joint: int, what: str, action: Callable[[canopen.RemoteNode], object]) -> object:
        assert self.model is not None
        node = self._nodes[self.model.node_ids[joint]]
        return self._sdo_on(node, f"{self.model.module_label(joint)}: {what}", action)

    def _sdo_on(
        self, node: canopen.RemoteNode, what: str, action: Callable[[canopen.RemoteNode], object]
    ) -> object:
        for attempt in range(_SDO_TRIES):
            while not node.sdo.responses.empty():  # a late reply to a timed-out request
                node.sdo.responses.get_nowait()
            try:
                return action(node)
            except SdoAbortedError as exc:
                raise CanProtocolError(f"{what}: {exc}") from None
            except SdoCommunicationError as exc:
                # Discovery is an SDO client on the same default channel: a reply meant for it
                # (or a lost frame) is retried, as CiA 301 leaves arbitration to the clients.
                if attempt + 1 == _SDO_TRIES:
                    raise CanProtocolError(f"{what}: {exc}") from None
                time.sleep(_SDO_RETRY_S)
        raise AssertionError("unreachable")

    def bring_up(
        self, period_s: float, following_error_rad: float, following_error_timeout_ms: int
    ) -> None:
        """Configure and enable every drive of the attached model; raises CanProtocolError."""
        model = self.model
        if model is None:
            raise CanProtocolError("no model attached")
        value, index = interpolation_period(period_s)
        window = round(following_error_rad * POSITION_UNITS_PER_RAD)
        for j in range(model.dof):
            self._download(j, MODES_OF_OPERATION, 0, struct.pack("<b", MODE_CSP))
            self._download(j, INTERPOLATION_TIME_PERIOD, 1, struct.pack("<B", value))
            self._download(j, INTERPOLATION_TIME_PERIOD, 2, struct.pack("<b", index))
            self._download(j, cia402.FOLLOWING_ERROR_WINDOW, 0, struct.pack("<I", window))
            timeout = struct.pack("<H", following_error_timeout_ms)
            self._download(j, cia402.FOLLOWING_ERROR_TIMEOUT, 0, timeout)
            rated = self._upload(j, MOTOR_RATED_TORQUE, "<I")
            heartbeat_ms = self._upload(j, PRODUCER_HEARTBEAT_TIME, "<H") or DEFAULT_HEARTBEAT_MS
            with self._lock:
                self._rated_nm[j] = rated / 1000.0 if rated else 1.0
                self.watch.heartbeat_period_ns[j] = heartbeat_ms * 1_000_000
            self._nodes[model.node_ids[j]].nmt.state = "OPERATIONAL"
            self._enable(j)
        log.info(
            "drives of %s (%s) in Operation enabled, CSP, %g ms cycle",
            model.model_id,
            model.sequence,
            period_s * 1e3,
        )

    def _download(self, joint: int, index: int, sub: int, data: bytes, what: str = "") -> None:
        what = what or f"write 0x{index:04X}:{sub} = {data.hex()}"
        self._sdo(joint, what, lambda node: node.sdo.download(index, sub, data))

    def _upload(self, joint: int, index: int, fmt: str) -> int:
        data = self._sdo(joint, f"read 0x{index:04X}", lambda node: node.sdo.upload(index, 0))
        assert isinstance(data, bytes | bytearray)
        return int(struct.unpack_from(fmt, data)[0])

    def _enable(self, joint: int) -> None:
        assert self.model is not None
        state = State.NOT_READY_TO_SWITCH_ON
        for _ in range(_STATE_MACHINE_STEPS):
            state = cia402.state_of(self._upload(joint, STATUSWORD, "<H"))
            command = cia402.command_towards(state)
            if command is None:
                return
            word = struct.pack("<H", int(command))
            self._download(joint, CONTROLWORD, 0, word, f"{command.name} in {state.label}")
        raise CanProtocolError(
            f"{self.model.module_label(joint)} did not reach Operation enabled "
            f"(stuck in {state.label})"
        )

    # -- the cycle ----------------------------------------------------------------------------
    def send_sync(self) -> None:
        """The SYNC, after the RPDOs of :meth:`send_targets`, in one send."""
        rows, self._cycle_rows = self._cycle_rows or (_SYNC_ONLY, 1), None
        bus = self.network.bus
        assert bus is not None  # connected in __init__
        with self.network.send_lock:
            send_rows(bus, rows[0], rows[1], _CYCLE_FUNCTION)
        self.watch.on_sync()

    def send_targets(self, targets_rad: np.ndarray, enabled: np.ndarray | None = None) -> None:
        """RPDO1 (0x607A) per enabled joint, packed now and sent with the next
        :meth:`send_sync`: the drives latch them at that SYNC. ValueError for a target that
        is not finite or does not fit 0x607A's INTEGER32."""
        # Plain Python over six joints: a numpy call costs little warm, but this runs once
        # per cycle in a process that sleeps between, cold (0.15 ms here with numpy).
        q = targets_rad.tolist() if isinstance(targets_rad, np.ndarray) else list(targets_rad)
        ids = self._rpdo_ids
        if enabled is not None:
            keep = enabled.tolist() if isinstance(enabled, np.ndarray) else list(enabled)
            pairs = [(i, x) for i, x, e in zip(ids, q, keep, strict=True) if e]
        else:
            pairs = list(zip(ids, q, strict=True))
        fields: list[int] = []
        for cob_id, x in pairs:
            try:
                units = round(float(x) * POSITION_UNITS_PER_RAD)  # half to even, as np.round
            except (ValueError, OverflowError):  # NaN, infinity
                units = _INT32_MAX + 1
            if abs(units) > _INT32_MAX:
                raise ValueError(f"targets {targets_rad!r} rad do not fit 0x607A (INTEGER32 µrad)")
            fields += (cob_id, 0, 4, units)
        n = len(pairs)
        packer = self._cycle_structs.get(n)
        if packer is None:
            packer = self._cycle_structs[n] = struct.Struct("<" + _RPDO1_ROW * n + _SYNC_ROW)
        self._cycle_rows = (packer.pack(*fields, COB_SYNC, 0, 0), n + 1)

    def _on_tpdo_frame(self, can_id: int, data: bytearray, timestamp: float) -> None:
        """One TPDO from canopen (an interface without taps: socketcan, virtual)."""
        fb = self.feedback
        slot = int(self._tpdo_slot[can_id & 0x7FF])
        j, which = slot >> 1, slot & 1
        if slot < 0 or j >= len(fb.position) or len(data) != _TPDO_DLC[which]:
            return
        if which == 0:
            p, v = _POS_VEL.unpack(data)
            fb.position[j] = p / POSITION_UNITS_PER_RAD
            fb.velocity[j] = v / VELOCITY_UNITS_PER_RAD_S
        else:
            t, sw = _TORQUE_STATUS.unpack(data)
            fb.effort[j] = t * self._rated_nm[j] / 1000.0
            fb.statusword[j] = sw
            self._check_statusword(j, sw)
        self.watch.on_tpdo(j, timestamp, which == 0)
        self._seen[j, which] = True
        self._complete(j, timestamp)

    def _complete(self, joint: int | np.ndarray, timestamp: float) -> None:
        """Once every expected node's TPDO1 and TPDO2 of the cycle are in: the joint state."""
        fb, seen, expected = self.feedback, self._seen, self.expected
        if np.any(expected[joint]) and seen[expected].all():
            seen[:] = False
            fb.stamp_ns = int(timestamp * 1e9)
            fb.cycles += 1
            if self.on_feedback is not None:
                self.on_feedback(fb)

    def _on_whole_cycle(self, batch: FrameBatch) -> bool:
        """The common case, every node's TPDO1 and TPDO2 in node order (one sample of the
        simulator, a full cycle): one ``struct.unpack``; False if ``batch`` is not that."""
        layout, fb = self._cycle_layout, self.feedback
        frames = batch.frames
        if layout is None or len(frames) != len(layout[0]) or len(fb.position) * 2 != len(frames):
            return False
        ids, dlcs, unpack = layout
        values = unpack.unpack(frames.tobytes())
        if values[0::5] != ids or values[2::5] != dlcs or any(values[1::5]):
            return False
        first, second = values[3::5], values[4::5]
        fb.position[:] = first[0::2]
        fb.position /= POSITION_UNITS_PER_RAD
        fb.velocity[:] = second[0::2]
        fb.velocity /= VELOCITY_UNITS_PER_RAD_S
        fb.effort[:] = first[1::2]
        fb.effort *= self._rated_nm / 1000.0
        fb.statusword[:] = second[1::2]
        if (fb.statusword & Statusword.FAULT).any():
            for j in np.flatnonzero(fb.statusword & Statusword.FAULT).tolist():
                self._check_statusword(j, int(fb.statusword[j]))
        # a TPDO2 would only repeat its TPDO1's receive time to the watch
        for j in range(len(fb.position)):
            self.watch.on_tpdo(j, batch.timestamp, True)
        self._seen[:] = True
        self._complete(np.arange(len(fb.position)), batch.timestamp)
        return True

    def _on_tpdo_batch(self, batch: FrameBatch) -> None:
        """TPDO1s and TPDO2s of any nodes, unpacked in one pass."""
        if self._on_whole_cycle(batch):
            return
        fb, slot_of = self.feedback, self._tpdo_slot
        frames = batch.frames
        slot = slot_of[frames["id"] & 0x7FF]
        joint, which = slot >> 1, slot & 1
        ok = (slot >= 0) & (joint < len(fb.position)) & (frames["dlc"] == _TPDO_DLC[which])
        if not ok.any():
            return
        data, joint, which = frames["data"][ok], joint[ok], which[ok]
        first = which == 0
        if first.any():
            pos_vel = data[first].view("<i4")  # (m, 2): 0x6064, 0x606C
            fb.position[joint[first]] = pos_vel[:, 0] / POSITION_UNITS_PER_RAD
            fb.velocity[joint[first]] = pos_vel[:, 1] / VELOCITY_UNITS_PER_RAD_S
        if not first.all():
            j2 = joint[~first]
            torque_status = np.ascontiguousarray(data[~first][:, :4])
            torque = torque_status.view("<i2")[:, 0]
            statusword = torque_status.view("<u2")[:, 1]
            fb.effort[j2] = torque * self._rated_nm[j2] / 1000.0
            fb.statusword[j2] = statusword
            for j, sw in zip(
                j2[(statusword & Statusword.FAULT) != 0].tolist(),
                statusword[(statusword & Statusword.FAULT) != 0].tolist(),
                strict=True,
            ):
                self._check_statusword(j, sw)
        for j, answers in zip(joint.tolist(), first.tolist(), strict=True):
            self.watch.on_tpdo(j, batch.timestamp, answers)
        self._seen[joint, which] = True
        self._complete(joint, batch.timestamp)

    # -- watchdogs ----------------------------------------------------------------------------
    def _fault(self, joint: int, reason: str, lost: bool) -> None:
        with self._lock:
            if joint in self._reported or self.model is None:
                return
            self._reported.add(joint)
            self.faults.append(
                DriveFault(joint, f"{self.model.module_label(joint)}: {reason}", lost)
            )

    def _check_statusword(self, j: int, sw: int) -> None:
        if j in self._reported:
            return
        if sw & Statusword.FAULT:
            what = "following error" if sw & Statusword.FOLLOWING_ERROR else "drive fault"
            self._fault(j, f"{what} (statusword 0x{sw:04X})", lost=False)

    def _emcy_handler(self, j: int) -> Callable[[int, bytearray, float], None]:
        def on_emcy(can_id: int, data: bytearray, timestamp: float) -> None:
            try:
                emcy = cia402.decode_emergency(can_id - COB_EMCY, bytes(data))
            except ValueError as exc:
                log.warning("malformed EMCY: %s", exc)
                return
            if emcy.code != cia402.EMCY_NO_ERROR:
                self._fault(j, emcy.describe(), lost=False)

        return on_emcy

    def _heartbeat_handler(self, j: int) -> Callable[[int, bytearray, float], None]:
        def on_heartbeat(can_id: int, data: bytearray, timestamp: float) -> None:
            if j < len(self.expected):
                self.watch.on_heartbeat(j, timestamp)
            if len(data) == 1 and data[0] == 0 and self.model is not None:
                self._fault(j, "rebooted (boot-up message)", lost=True)

        return on_heartbeat

    def drop(self, joint: int) -> None:
        """Stop waiting for ``joint``'s TPDOs (its module is gone)."""
        self.expected[joint] = False

    def rearm(self) -> None:
        """Start the watchdogs afresh (call once the drives are up and streaming)."""
        self.watch.restart()

    def check_watchdogs(self, now_ns: int, tpdo_timeout_ns: int, cycle_ns: int) -> None:
        """Queue a lost-module fault for every node :class:`LossWatch` finds gone."""
        for j, reason in self.watch.lost(now_ns, self.expected.tolist(), tpdo_timeout_ns, cycle_ns):
            self._fault(j, f"{reason}: unplugged?", lost=True)

    def take_faults(self) -> list[DriveFault]:
        with self._lock:
            faults, self.faults = self.faults, []
        return faults
