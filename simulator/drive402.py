"""A simulated CiA 402 drive in cyclic synchronous position mode (CSP, mode 8).

One :class:`Drive402` per module's ``LocalNode``. It implements, against an :class:`Axis` (one
joint of :class:`simulator.twin.ArmTwin`, whose servo and arm dynamics make the motion, or the
:class:`IdealAxis` of :func:`ideal_drive`, the default of a chain with no twin):

- the power state machine of :mod:`common.canbus.cia402` on 0x6040 writes (SDO or RPDO2), with
  the statusword 0x6041; entering *Operation enabled* takes the actual position as the demand,
  so the axis never jumps; leaving it (or any fault) makes the axis hold where it is;
- modes 0x6060/0x6061: only 8 (CSP) is accepted, another value aborts the SDO write;
- on each SYNC, in NMT Operational: the target 0x607A of the last RPDO1 becomes the new demand,
  reached linearly over the interpolation period 0x60C2 (the slope is the velocity
  feed-forward); then TPDO1 (0x6064 position, 0x606C velocity) and TPDO2 (0x6077 torque,
  0x6041 statusword) go out, each every N-th SYNC by its transmission type (0x1800/0x1801:2);
- the following error: demand minus actual over the window 0x6065 for longer than 0x6066 ms
  sets statusword bit 13, faults the drive and sends EMCY 0x8611 (COB-ID 0x80 + node);
  fault reset (controlword bit 7, rising edge) clears it and sends EMCY 0x0000.

:func:`run_cycle` is the same PDO behaviour for all the drives of a chain at once: a sample of
RPDO1s and SYNCs in, numpy rows of every TPDO out, packed in one call (the chain's fast path on
the ``zenoh`` interface; frame by frame through canopen otherwise).
"""

from __future__ import annotations

import logging
import struct
import time
from collections.abc import Mapping
from typing import Protocol

import canopen
import numpy as np
from canopen.objectdictionary import ODVariable, datatypes
from canopen.sdo.exceptions import SdoAbortedError

from common.canbus import cia402
from common.canbus.cia402 import Emergency, State, Statusword
from common.canbus.frames import RECORD
from common.canbus.objects import (
    COB_RPDO1,
    COB_RPDO2,
    COB_SYNC,
    COB_TPDO1,
    COB_TPDO2,
    CONTROLWORD,
    ERROR_REGISTER,
    INTERPOLATION_TIME_PERIOD,
    MODE_CSP,
    MODES_OF_OPERATION,
    MODES_OF_OPERATION_DISPLAY,
    MOTOR_RATED_TORQUE,
    POSITION_ACTUAL_VALUE,
    POSITION_UNITS_PER_RAD,
    STATUSWORD,
    TARGET_POSITION,
    TORQUE_ACTUAL_VALUE,
    TPDO1_COMMUNICATION,
    TPDO2_COMMUNICATION,
    VELOCITY_ACTUAL_VALUE,
    VELOCITY_UNITS_PER_RAD_S,
)

__all__ = [
    "DEFAULT_FOLLOWING_ERROR_TIMEOUT_MS",
    "DEFAULT_FOLLOWING_ERROR_WINDOW_RAD",
    "Axis",
    "Drive402",
    "IdealAxis",
    "ideal_drive",
    "run_cycle",
]

log = logging.getLogger("moirs.sim.drive402")

#: the servo saturates at 0.05 rad of error (simulator.dynamics); twice that is a real fault
DEFAULT_FOLLOWING_ERROR_WINDOW_RAD = 0.1
DEFAULT_FOLLOWING_ERROR_TIMEOUT_MS = 50
_ABORT_VALUE_RANGE = 0x06090030
_ERROR_REGISTER_GENERIC = 0x01
_POS = struct.Struct("<ii")
_TORQUE_STATUS = struct.Struct("<hH")
# RECORD rows (id u32, flags u8, DLC u8, 8 data bytes) of TPDO1 and TPDO2, for struct
_TPDO1_ROW = "IBBii"
_TPDO2_ROW = "IBBhH4x"
#: one drive's answer to a SYNC: node, TPDO1 due, 0x6064, 0x606C, TPDO2 due, 0x6077, 0x6041
SyncRow = tuple[int, bool, int, int, bool, int, int]


class Axis(Protocol):
    """One joint as the drive sees it: command it, hold it, read it (SI units)."""

    def command(self, q_rad: float, period_s: float, at_s: float | None = None) -> None:
        """Reach ``q_rad`` linearly over ``period_s`` from the demand at ``at_s`` (the SYNC's
        time on the wire, UNIX s; None: now)."""

    def hold(self) -> None:
        """Hold the current position (brake-like), dropping the demand."""

    def demand_rad(self) -> float: ...

    def actual(self) -> tuple[float, float, float]:
        """``(q_rad, v_rad_s, tau_nm)`` of the joint now."""


class IdealAxis:
    """An axis with no dynamics: it is wherever it was last commanded, with no torque."""

    def __init__(self) -> None:
        self.q_rad = 0.0
        self.v_rad_s = 0.0

    def command(self, q_rad: float, period_s: float, at_s: float | None = None) -> None:
        self.v_rad_s = (q_rad - self.q_rad) / period_s
        self.q_rad = q_rad

    def hold(self) -> None:
        self.v_rad_s = 0.0

    def demand_rad(self) -> float:
        return self.q_rad

    def actual(self) -> tuple[float, float, float]:
        return self.q_rad, self.v_rad_s, 0.0


def ideal_drive(node: canopen.LocalNode) -> Drive402:
    """A :class:`Drive402` on an :class:`IdealAxis`: the drive of a chain without a twin."""
    return Drive402(node, IdealAxis())


def _add_variable(
    od: canopen.ObjectDictionary,
    index: int,
    name: str,
    data_type: int,
    default: int,
    access: str = "rw",
) -> None:
    if index in od:
        return
    var = ODVariable(name, index, 0)
    var.data_type = data_type
    var.access_type = access
    var.default = default
    var.pdo_mappable = access == "ro"
    od.add_object(var)


def _local(node: canopen.LocalNode, index: int, sub: int, fmt: str) -> int:
    """An integer object of the node's own dictionary (stored value or default)."""
    return int(struct.unpack_from(fmt, node.get_data(index, sub))[0])


class Drive402:
    """The CiA 402 CSP behaviour of one module's ``LocalNode`` (see the module docstring)."""

    def __init__(self, node: canopen.LocalNode, axis: Axis) -> None:
        self.node = node
        self.axis = axis
        self.state = State.SWITCH_ON_DISABLED  # transitions 0 and 1 happen at power-up
        self.following_error = False
        self.mode = MODE_CSP
        self.target = 0  # position units, last RPDO1 or SDO write
        self.window = round(DEFAULT_FOLLOWING_ERROR_WINDOW_RAD * POSITION_UNITS_PER_RAD)
        self.timeout_ms = DEFAULT_FOLLOWING_ERROR_TIMEOUT_MS
        self.period_s = self._period_of(node)
        self.node_id = int(node.id or 0)
        self.rated_torque_nm = _local(node, MOTOR_RATED_TORQUE, 0, "<I") / 1000.0
        self._controlword = 0
        self._over_since_ns: int | None = None
        self._every = {TPDO1_COMMUNICATION: 1, TPDO2_COMMUNICATION: 1}
        self._syncs = 0
        od = node.object_dictionary
        u16, u32, i32 = datatypes.UNSIGNED16, datatypes.UNSIGNED32, datatypes.INTEGER32
        _add_variable(od, cia402.FOLLOWING_ERROR_WINDOW, "Following error window", u32, self.window)
        _add_variable(
            od, cia402.FOLLOWING_ERROR_TIMEOUT, "Following error time out", u16, self.timeout_ms
        )
        _add_variable(
            od, cia402.FOLLOWING_ERROR_ACTUAL_VALUE, "Following error actual value", i32, 0, "ro"
        )
        _add_variable(od, cia402.POSITION_DEMAND_VALUE, "Position demand value", i32, 0, "ro")
        node.add_write_callback(self._on_write)
        node.add_read_callback(self._on_read)
        network = node.network
        network.subscribe(COB_SYNC, self._on_sync)
        network.subscribe(COB_RPDO1 + self.node_id, self._on_rpdo1)
        network.subscribe(COB_RPDO2 + self.node_id, self._on_rpdo2)

    @staticmethod
    def _period_of(node: canopen.LocalNode) -> float:
        value = _local(node, INTERPOLATION_TIME_PERIOD, 1, "<B")
        index = _local(node, INTERPOLATION_TIME_PERIOD, 2, "<b")
        return float(value) * 10.0**index

    # -- statusword and the state machine -----------------------------------------------------
    @property
    def statusword(self) -> int:
        extra = Statusword.FOLLOWING_ERROR if self.following_error else 0
        if self.state is State.OPERATION_ENABLED:
            extra |= Statusword.DRIVE_FOLLOWS_COMMAND
        return cia402.statusword_of(self.state, extra)

    def _apply_controlword(self, controlword: int) -> None:
        before = self.state
        self.state = cia402.next_state(before, controlword, self._controlword)
        self._controlword = controlword
        if self.state is before:
            return
        log.debug("node %d: %s -> %s", self.node_id, before.label, self.state.label)
        if self.state is State.OPERATION_ENABLED:
            q, _, _ = self.axis.actual()
            self.target = round(q * POSITION_UNITS_PER_RAD)  # CSP starts where the axis is
            self.axis.command(q, self.period_s)
        elif before is State.OPERATION_ENABLED:
            self.axis.hold()
        if before is State.FAULT:
            self.following_error = False
            self._over_since_ns = None
            self._emergency(cia402.EMCY_NO_ERROR, 0)

    def fault(self, code: int) -> None:
        """Fault reaction: hold the axis, enter Fault, send the EMCY ``code``."""
        if self.state in (State.FAULT, State.FAULT_REACTION_ACTIVE):
            return
        self.axis.hold()
        self.state = State.FAULT
        self._emergency(code, _ERROR_REGISTER_GENERIC)

    def _emergency(self, code: int, register: int) -> None:
        self.node.data_store.setdefault(ERROR_REGISTER, {})[0] = bytes([register])
        emcy = Emergency(self.node_id, code, register)
        self.node.network.send_message(emcy.cob_id, cia402.encode_emergency(emcy))

    # -- SDO ----------------------------------------------------------------------------------
    def _on_write(self, index: int, subindex: int, od: object, data: bytes) -> None:
        if index == CONTROLWORD:
            self._apply_controlword(struct.unpack_from("<H", data)[0])
        elif index == MODES_OF_OPERATION:
            mode = struct.unpack_from("<b", data)[0]
            if mode != MODE_CSP:
                raise SdoAbortedError(_ABORT_VALUE_RANGE)  # only CSP is implemented
            self.mode = mode
        elif index == TARGET_POSITION:
            self.target = struct.unpack_from("<i", data)[0]
        elif index == cia402.FOLLOWING_ERROR_WINDOW:
            self.window = struct.unpack_from("<I", data)[0]
        elif index == cia402.FOLLOWING_ERROR_TIMEOUT:
            self.timeout_ms = struct.unpack_from("<H", data)[0]
        elif index == INTERPOLATION_TIME_PERIOD and subindex in (1, 2):
            value = (
                data[0] if subindex == 1 else _local(self.node, INTERPOLATION_TIME_PERIOD, 1, "<B")
            )
            power = (
                struct.unpack_from("<b", data)[0]
                if subindex == 2
                else _local(self.node, INTERPOLATION_TIME_PERIOD, 2, "<b")
            )
            period = float(value) * 10.0 ** int(power)
            if not period > 0:
                raise SdoAbortedError(_ABORT_VALUE_RANGE)
            self.period_s = period
        elif index in self._every and subindex == 2:
            kind = data[0]
            # 1..240: every kind-th SYNC; anything else (event driven) we send every SYNC
            self._every[index] = kind if 1 <= kind <= 240 else 1

    def _on_read(self, index: int, subindex: int, od: object) -> int | None:
        if index == STATUSWORD:
            return self.statusword
        if index == MODES_OF_OPERATION_DISPLAY:
            return self.mode
        if index in (POSITION_ACTUAL_VALUE, VELOCITY_ACTUAL_VALUE, TORQUE_ACTUAL_VALUE):
            q, v, tau = self.axis.actual()
            return {
                POSITION_ACTUAL_VALUE: round(q * POSITION_UNITS_PER_RAD),
                VELOCITY_ACTUAL_VALUE: round(v * VELOCITY_UNITS_PER_RAD_S),
                TORQUE_ACTUAL_VALUE: self._permille(tau),
            }[index]
        if index == cia402.POSITION_DEMAND_VALUE:
            return round(self.axis.demand_rad() * POSITION_UNITS_PER_RAD)
        if index == cia402.FOLLOWING_ERROR_ACTUAL_VALUE:
            return round((self.axis.demand_rad() - self.axis.actual()[0]) * POSITION_UNITS_PER_RAD)
        return None

    def _permille(self, tau_nm: float) -> int:
        return max(-32768, min(32767, round(tau_nm / self.rated_torque_nm * 1000.0)))

    # -- PDO and SYNC -------------------------------------------------------------------------
    def _operational(self) -> bool:
        return self.node.nmt.state == "OPERATIONAL"

    def _on_rpdo1(self, can_id: int, data: bytearray, timestamp: float) -> None:
        if len(data) >= 4:
            self.latch(struct.unpack_from("<i", data)[0])

    def latch(self, target: int) -> None:
        """An RPDO1's target position (0x607A), taken in NMT Operational only."""
        if self._operational():
            self.target = target

    def _on_rpdo2(self, can_id: int, data: bytearray, timestamp: float) -> None:
        if len(data) >= 2 and self._operational():
            self._apply_controlword(struct.unpack_from("<H", data)[0])

    def _on_sync(self, can_id: int, data: bytearray, timestamp: float) -> None:
        row = self.sync(timestamp or None)
        if row is None:
            return
        node_id, tpdo1, q, v, tpdo2, torque, status = row
        send = self.node.network.send_message
        if tpdo1:
            send(COB_TPDO1 + node_id, _POS.pack(q, v))
        if tpdo2:
            send(COB_TPDO2 + node_id, _TORQUE_STATUS.pack(torque, status))

    def sync(self, at_s: float | None = None) -> SyncRow | None:
        """A SYNC (on the wire at ``at_s``, UNIX s; None: now): the latched target becomes
        the demand; the TPDO values, None outside NMT Operational (the frames are the
        caller's to send)."""
        if not self._operational():
            return None
        if self.state is State.OPERATION_ENABLED:
            self.axis.command(self.target / POSITION_UNITS_PER_RAD, self.period_s, at_s)
        q, v, tau = self.axis.actual()
        if self.state is State.OPERATION_ENABLED:
            self._check_following_error(self.axis.demand_rad() - q)
        self._syncs += 1
        return (
            self.node_id,
            self._syncs % self._every[TPDO1_COMMUNICATION] == 0,
            round(q * POSITION_UNITS_PER_RAD),
            round(v * VELOCITY_UNITS_PER_RAD_S),
            self._syncs % self._every[TPDO2_COMMUNICATION] == 0,
            self._permille(tau),
            self.statusword,
        )

    def _check_following_error(self, error_rad: float) -> None:
        if abs(error_rad) * POSITION_UNITS_PER_RAD <= self.window or self.window == 0xFFFFFFFF:
            self._over_since_ns = None
            self.following_error = False
            return
        now = time.monotonic_ns()
        if self._over_since_ns is None:
            self._over_since_ns = now
        if now - self._over_since_ns >= self.timeout_ms * 1_000_000:
            self.following_error = True
            log.warning(
                "node %d: following error %.3f rad over the window", self.node_id, error_rad
            )
            self.fault(cia402.EMCY_FOLLOWING_ERROR)


def _tpdo_rows(rows: list[SyncRow]) -> np.ndarray:
    """Every TPDO1 and TPDO2 of ``rows`` as frame rows (:data:`RECORD`), drive by drive, TPDO1
    before TPDO2 as each drive puts them on the wire, packed by one ``struct.pack``."""
    fmt: list[str] = ["<"]
    values: list[int] = []
    for node, tpdo1, q, v, tpdo2, torque, status in rows:
        if tpdo1:
            fmt.append(_TPDO1_ROW)
            values += (COB_TPDO1 + node, 0, _POS.size, q, v)
        if tpdo2:
            fmt.append(_TPDO2_ROW)
            values += (COB_TPDO2 + node, 0, _TORQUE_STATUS.size, torque, status)
    return np.frombuffer(struct.pack("".join(fmt), *values), dtype=RECORD)


def run_cycle(
    drives: Mapping[int, Drive402], frames: np.ndarray, sent_s: float | None = None
) -> np.ndarray:
    """RPDO1s and SYNCs (numpy frame rows, in wire order) for ``drives`` (node id -> drive);
    the TPDO rows they answer with. Other frames are ignored: they take the frame path.
    ``sent_s``: when the frames were on the wire (UNIX s), the time of their SYNCs."""
    ids = frames["id"]
    out: list[SyncRow] = []
    start = 0
    for end in [*np.flatnonzero(ids == COB_SYNC).tolist(), len(frames)]:
        seg = frames[start:end]
        rpdo = seg[(seg["id"] > COB_RPDO1) & (seg["id"] < COB_RPDO1 + 0x80) & (seg["dlc"] >= 4)]
        if len(rpdo):
            targets = np.ascontiguousarray(rpdo["data"][:, :4]).view("<i4")[:, 0]
            for node, target in zip(
                (rpdo["id"] - COB_RPDO1).tolist(), targets.tolist(), strict=True
            ):
                drive = drives.get(node)
                if drive is not None:
                    drive.latch(target)
        if end < len(frames):
            out += [row for drive in drives.values() if (row := drive.sync(sent_s)) is not None]
        start = end + 1
    return _tpdo_rows(out)
