"""CiA 402 (drive profile) helpers shared by the simulated drives and the actuator bus.

The object indices live in :mod:`common.canbus.objects`; this module adds what both ends of the
402 state machine need: the controlword commands, the statusword bits, the power states and the
transition function, and the EMCY error codes moirs uses. The power state machine (CiA 402-2
§6.2, figure "state machine")::

    Not ready --0/1--> Switch on disabled --2 shutdown--> Ready to switch on --3 switch on-->
    Switched on --4 enable operation--> Operation enabled
    any state --13 fault--> Fault reaction active --14--> Fault
    Fault --15 fault reset--> Switch on disabled

    cw = Controlword.SHUTDOWN; cw = Controlword.SWITCH_ON; cw = Controlword.ENABLE_OPERATION
    state_of(statusword) is State.OPERATION_ENABLED
"""

from __future__ import annotations

import enum
import struct
from dataclasses import dataclass

from common.canbus.objects import COB_EMCY

__all__ = [
    "EMCY_FOLLOWING_ERROR",
    "EMCY_HEARTBEAT",
    "EMCY_NO_ERROR",
    "FOLLOWING_ERROR_ACTUAL_VALUE",
    "FOLLOWING_ERROR_TIMEOUT",
    "FOLLOWING_ERROR_WINDOW",
    "POSITION_DEMAND_VALUE",
    "Controlword",
    "Emergency",
    "State",
    "Statusword",
    "command_towards",
    "decode_emergency",
    "encode_emergency",
    "next_state",
    "state_of",
    "statusword_of",
]

# -- 402 objects that objects.py does not list --------------------------------------------
POSITION_DEMAND_VALUE = 0x6062  #: the interpolated target the position loop follows
FOLLOWING_ERROR_WINDOW = 0x6065  #: UNSIGNED32, position units; 0xFFFFFFFF switches it off
FOLLOWING_ERROR_TIMEOUT = 0x6066  #: UNSIGNED16, ms the error may stay over the window
FOLLOWING_ERROR_ACTUAL_VALUE = 0x60F4  #: INTEGER32, position units

# -- EMCY error codes (CiA 301 table 21, CiA 402 annex) -------------------------------------
EMCY_NO_ERROR = 0x0000  #: "error reset or no error", sent on fault reset
EMCY_FOLLOWING_ERROR = 0x8611  #: positioning controller: following error
EMCY_HEARTBEAT = 0x8130  #: monitoring: life guard or heartbeat error


class Controlword(enum.IntEnum):
    """0x6040 commands (bits 0-3 and 7) of CiA 402-2 table 42."""

    DISABLE_VOLTAGE = 0x0000
    QUICK_STOP = 0x0002
    SHUTDOWN = 0x0006
    SWITCH_ON = 0x0007
    DISABLE_OPERATION = 0x0007
    ENABLE_OPERATION = 0x000F
    FAULT_RESET = 0x0080


class Statusword(enum.IntFlag):
    """0x6041 bits; bits 12 and 13 have their cyclic-synchronous-position meaning."""

    READY_TO_SWITCH_ON = 1 << 0
    SWITCHED_ON = 1 << 1
    OPERATION_ENABLED = 1 << 2
    FAULT = 1 << 3
    VOLTAGE_ENABLED = 1 << 4
    QUICK_STOP = 1 << 5  #: active low: 0 means a quick stop is running
    SWITCH_ON_DISABLED = 1 << 6
    WARNING = 1 << 7
    REMOTE = 1 << 9
    TARGET_REACHED = 1 << 10
    INTERNAL_LIMIT_ACTIVE = 1 << 11
    DRIVE_FOLLOWS_COMMAND = 1 << 12  #: CSP: the drive follows the target value
    FOLLOWING_ERROR = 1 << 13  #: CSP: the following error is over the window


class State(enum.Enum):
    """The power states, each with the (mask, value) that identifies it in the statusword."""

    NOT_READY_TO_SWITCH_ON = (0x4F, 0x00)
    SWITCH_ON_DISABLED = (0x4F, 0x40)
    READY_TO_SWITCH_ON = (0x6F, 0x21)
    SWITCHED_ON = (0x6F, 0x23)
    OPERATION_ENABLED = (0x6F, 0x27)
    QUICK_STOP_ACTIVE = (0x6F, 0x07)
    FAULT_REACTION_ACTIVE = (0x4F, 0x0F)
    FAULT = (0x4F, 0x08)

    @property
    def label(self) -> str:
        return self.name.replace("_", " ").capitalize()


_POWERED = (State.SWITCHED_ON, State.OPERATION_ENABLED, State.QUICK_STOP_ACTIVE)


def state_of(statusword: int) -> State:
    """The power state a statusword reports; ``ValueError`` for a pattern 402 does not define."""
    for state in State:
        mask, value = state.value
        if statusword & mask == value:
            return state
    raise ValueError(f"statusword 0x{statusword:04X} matches no CiA 402 power state")


def statusword_of(state: State, extra: int = 0) -> int:
    """The statusword of ``state``, with voltage enabled where power is on, plus ``extra`` bits."""
    word = state.value[1]
    if state in _POWERED:
        word |= Statusword.VOLTAGE_ENABLED
    return word | Statusword.REMOTE | extra


def next_state(state: State, controlword: int, previous_controlword: int = 0) -> State:
    """The power state after the drive receives ``controlword`` (CiA 402 transitions 2-12, 15, 16).

    Fault reset acts on the rising edge of bit 7, so the previous controlword is needed.
    Transitions 0, 1, 13 and 14 are the drive's own (power-up, fault) and not commands.
    """
    if state in (State.FAULT, State.FAULT_REACTION_ACTIVE):
        rising = controlword & 0x80 and not previous_controlword & 0x80
        return State.SWITCH_ON_DISABLED if rising and state is State.FAULT else state
    if state is State.NOT_READY_TO_SWITCH_ON:
        return state
    if controlword & 0x80:  # fault reset outside Fault: no transition
        return state
    if not controlword & 0x02:  # disable voltage: 7, 9, 10, 12
        return State.SWITCH_ON_DISABLED
    if not controlword & 0x04:  # quick stop: 11 from Operation enabled, else 7, 10
        if state in (State.OPERATION_ENABLED, State.QUICK_STOP_ACTIVE):
            return State.QUICK_STOP_ACTIVE
        return State.SWITCH_ON_DISABLED
    command = controlword & 0x0F
    if command in (0x06, 0x0E):  # shutdown: 2, 6, 8
        return State.READY_TO_SWITCH_ON if state is not State.QUICK_STOP_ACTIVE else state
    if command == 0x07:  # switch on (3) or disable operation (5)
        if state in (State.READY_TO_SWITCH_ON, State.OPERATION_ENABLED):
            return State.SWITCHED_ON
        return state
    if command == 0x0F:  # enable operation: 4, 16; from Ready, 3 then 4 (allowed by 402)
        if state in (State.READY_TO_SWITCH_ON, State.SWITCHED_ON, State.QUICK_STOP_ACTIVE):
            return State.OPERATION_ENABLED
        return state
    return state


def command_towards(state: State, goal: State = State.OPERATION_ENABLED) -> Controlword | None:
    """The next controlword on the way from ``state`` to ``goal`` (Operation enabled or
    Switch on disabled); ``None`` once there."""
    if state is goal:
        return None
    if state is State.FAULT:
        return Controlword.FAULT_RESET
    if goal is State.SWITCH_ON_DISABLED:
        return Controlword.DISABLE_VOLTAGE
    if goal is not State.OPERATION_ENABLED:
        raise ValueError(f"goal must be Operation enabled or Switch on disabled, got {goal.label}")
    return {
        State.SWITCH_ON_DISABLED: Controlword.SHUTDOWN,
        State.READY_TO_SWITCH_ON: Controlword.SWITCH_ON,
        State.SWITCHED_ON: Controlword.ENABLE_OPERATION,
        State.QUICK_STOP_ACTIVE: Controlword.ENABLE_OPERATION,
    }.get(state)


@dataclass(frozen=True, slots=True)
class Emergency:
    """One EMCY frame (COB-ID 0x80 + node): error code, error register, 5 manufacturer bytes."""

    node_id: int
    code: int
    register: int = 0
    manufacturer: bytes = bytes(5)

    @property
    def cob_id(self) -> int:
        return COB_EMCY + self.node_id

    def describe(self) -> str:
        names = {
            EMCY_NO_ERROR: "error reset",
            EMCY_FOLLOWING_ERROR: "following error",
            EMCY_HEARTBEAT: "heartbeat error",
        }
        return f"EMCY 0x{self.code:04X} ({names.get(self.code, 'device error')})"


def encode_emergency(emcy: Emergency) -> bytes:
    return struct.pack("<HB", emcy.code, emcy.register) + emcy.manufacturer[:5].ljust(5, b"\0")


def decode_emergency(node_id: int, data: bytes) -> Emergency:
    if len(data) != 8:
        raise ValueError(f"an EMCY frame carries 8 bytes, got {len(data)}: {bytes(data).hex()}")
    code, register = struct.unpack_from("<HB", data)
    return Emergency(node_id, code, register, bytes(data[3:8]))
