"""CiA 402: the power state machine, and the simulated CSP drive on real CAN frames."""

from __future__ import annotations

import queue
import struct
import time
from collections.abc import Iterator

import can
import canopen
import pytest
from canopen.sdo.exceptions import SdoAbortedError

from common.canbus import cia402
from common.canbus.cia402 import Controlword, State, Statusword
from common.canbus.objects import (
    COB_EMCY,
    COB_RPDO1,
    COB_SYNC,
    COB_TPDO2,
    CONTROLWORD,
    MODES_OF_OPERATION,
    STATUSWORD,
)
from services.discovery.scanner import ChainScanner
from simulator.chain import SimChain
from simulator.twin import ArmTwin


def test_statusword_identifies_every_state() -> None:
    for state in State:
        assert cia402.state_of(cia402.statusword_of(state)) is state
        # bits outside the state mask (warning, remote, following error) do not change it
        word = cia402.statusword_of(state, Statusword.WARNING | Statusword.FOLLOWING_ERROR)
        assert cia402.state_of(word) is state
    with pytest.raises(ValueError, match="0x0001"):
        cia402.state_of(0x0001)


@pytest.mark.parametrize(
    ("state", "controlword", "expected"),
    [
        (State.SWITCH_ON_DISABLED, Controlword.SHUTDOWN, State.READY_TO_SWITCH_ON),  # 2
        (State.READY_TO_SWITCH_ON, Controlword.SWITCH_ON, State.SWITCHED_ON),  # 3
        (State.SWITCHED_ON, Controlword.ENABLE_OPERATION, State.OPERATION_ENABLED),  # 4
        (State.OPERATION_ENABLED, Controlword.DISABLE_OPERATION, State.SWITCHED_ON),  # 5
        (State.SWITCHED_ON, Controlword.SHUTDOWN, State.READY_TO_SWITCH_ON),  # 6
        (State.READY_TO_SWITCH_ON, Controlword.DISABLE_VOLTAGE, State.SWITCH_ON_DISABLED),  # 7
        (State.OPERATION_ENABLED, Controlword.SHUTDOWN, State.READY_TO_SWITCH_ON),  # 8
        (State.OPERATION_ENABLED, Controlword.DISABLE_VOLTAGE, State.SWITCH_ON_DISABLED),  # 9
        (State.SWITCHED_ON, Controlword.QUICK_STOP, State.SWITCH_ON_DISABLED),  # 10
        (State.OPERATION_ENABLED, Controlword.QUICK_STOP, State.QUICK_STOP_ACTIVE),  # 11
        (State.QUICK_STOP_ACTIVE, Controlword.DISABLE_VOLTAGE, State.SWITCH_ON_DISABLED),  # 12
        (State.QUICK_STOP_ACTIVE, Controlword.ENABLE_OPERATION, State.OPERATION_ENABLED),  # 16
        # no transition: enable operation straight from Switch on disabled is not allowed
        (State.SWITCH_ON_DISABLED, Controlword.ENABLE_OPERATION, State.SWITCH_ON_DISABLED),
        (State.FAULT, Controlword.ENABLE_OPERATION, State.FAULT),
    ],
)
def test_transitions(state: State, controlword: int, expected: State) -> None:
    assert cia402.next_state(state, controlword) is expected


def test_fault_reset_acts_on_the_rising_edge_only() -> None:
    assert cia402.next_state(State.FAULT, Controlword.FAULT_RESET, 0x000F) is (
        State.SWITCH_ON_DISABLED
    )
    assert cia402.next_state(State.FAULT, Controlword.FAULT_RESET, 0x0080) is State.FAULT


@pytest.mark.parametrize("start", list(State))
def test_command_towards_reaches_operation_enabled(start: State) -> None:
    if start in (State.NOT_READY_TO_SWITCH_ON, State.FAULT_REACTION_ACTIVE):
        assert cia402.command_towards(start) is None  # the drive leaves these by itself
        return
    state, steps = start, 0
    while (command := cia402.command_towards(state)) is not None and steps < 5:
        state, steps = cia402.next_state(state, command), steps + 1
    assert state is State.OPERATION_ENABLED
    assert steps <= 4


# -- the simulated drive, over real frames on a virtual bus --------------------------------
@pytest.fixture
def drive_node() -> Iterator[tuple[canopen.Network, canopen.RemoteNode, ArmTwin]]:
    channel = f"cia402-{time.monotonic_ns()}"
    twin = ArmTwin()
    chain = SimChain(
        can.Bus(interface="virtual", channel=channel), "H1", drive_factory=twin.drive_factory
    )
    twin.bind(chain)
    network = canopen.Network(can.Bus(interface="virtual", channel=channel))
    network.connect()
    with chain, twin:
        scanner = ChainScanner(network)
        assert scanner.extend() is not None
        node = network.add_node(canopen.RemoteNode(1, canopen.ObjectDictionary()))
        yield network, node, twin
        scanner.close()
    network.disconnect()


def _status(node: canopen.RemoteNode) -> int:
    return int(struct.unpack("<H", node.sdo.upload(STATUSWORD, 0))[0])


def _command(node: canopen.RemoteNode, word: int) -> None:
    node.sdo.download(CONTROLWORD, 0, struct.pack("<H", word))


def test_drive_refuses_modes_other_than_csp(drive_node) -> None:
    _, node, _ = drive_node
    node.sdo.download(MODES_OF_OPERATION, 0, struct.pack("<b", 8))
    with pytest.raises(SdoAbortedError, match="0x06090030"):
        node.sdo.download(MODES_OF_OPERATION, 0, struct.pack("<b", 1))  # profile position


def test_following_error_faults_with_emcy_and_reset_clears_it(drive_node) -> None:
    network, node, _ = drive_node
    frames: queue.Queue[tuple[int, bytes]] = queue.Queue()
    network.subscribe(COB_EMCY + 1, lambda cob, data, ts: frames.put((cob, bytes(data))))
    node.nmt.state = "OPERATIONAL"
    for command in (Controlword.SHUTDOWN, Controlword.SWITCH_ON, Controlword.ENABLE_OPERATION):
        _command(node, command)
    assert cia402.state_of(_status(node)) is State.OPERATION_ENABLED
    node.sdo.download(cia402.FOLLOWING_ERROR_WINDOW, 0, struct.pack("<I", 1000))  # 1 mrad
    node.sdo.download(cia402.FOLLOWING_ERROR_TIMEOUT, 0, struct.pack("<H", 0))
    tpdo2: queue.Queue[int] = queue.Queue()
    network.subscribe(COB_TPDO2 + 1, lambda cob, data, ts: tpdo2.put(struct.unpack("<hH", data)[1]))
    # A target 1 rad away: the servo cannot be there within one cycle.
    network.send_message(COB_RPDO1 + 1, struct.pack("<i", 1_000_000))
    network.send_message(COB_SYNC, b"")
    time.sleep(0.05)
    network.send_message(COB_SYNC, b"")
    cob, data = frames.get(timeout=2.0)
    emcy = cia402.decode_emergency(cob - COB_EMCY, data)
    assert emcy.code == cia402.EMCY_FOLLOWING_ERROR and emcy.register & 0x01
    word = _status(node)
    assert cia402.state_of(word) is State.FAULT and word & Statusword.FOLLOWING_ERROR
    last_tpdo = None
    while not tpdo2.empty():
        last_tpdo = tpdo2.get()
    assert last_tpdo is not None and last_tpdo & Statusword.FAULT
    # Fault reset: back to Switch on disabled, and an EMCY "no error".
    _command(node, Controlword.FAULT_RESET)
    cob, data = frames.get(timeout=2.0)
    assert cia402.decode_emergency(1, data).code == cia402.EMCY_NO_ERROR
    word = _status(node)
    assert cia402.state_of(word) is State.SWITCH_ON_DISABLED
    assert not word & Statusword.FOLLOWING_ERROR
