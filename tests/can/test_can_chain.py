"""The CAN chain in one process: the simulator and discovery on python-can's ``virtual`` bus.

Real parts throughout: canopen ``LocalNode`` modules, our LSS slave and master, canopen
``RemoteNode`` as an independent SDO client. Cross-process tests are in
test_can_chain_processes.py.
"""

from __future__ import annotations

import dataclasses
import itertools
import struct
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

import can
import canopen
import pytest

from common.canbus import objects as od
from common.canbus.busload import cycle_load, frames_per_second
from common.canbus.cia402 import State, state_of
from common.canbus.zenoh_bus import decode_frame, encode_frame
from common.fabric.exceptions import CanProtocolError
from common.fabric.messages import Sequence as SequenceMessage
from services.discovery.service import Discovery
from simulator import Faults, SimChain

_channels = itertools.count()
HEARTBEAT_MS = 100


def _until(predicate: Callable[[], bool], timeout: float = 1.0) -> bool:
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.002)
    return True


def _channel() -> str:
    return f"test-chain-{next(_channels)}"


class Watch:
    """The sequences discovery published, with their arrival times."""

    def __init__(self, discovery: Discovery) -> None:
        self.events: list[tuple[float, SequenceMessage | None]] = []
        self._cv = threading.Condition()
        discovery.listeners.append(self._on)

    def _on(self, message: SequenceMessage | None) -> None:
        with self._cv:
            self.events.append((time.monotonic(), message))
            self._cv.notify_all()

    @property
    def current(self) -> str | None:
        with self._cv:
            if not self.events:
                return None
            message = self.events[-1][1]
            return message.sequence if message else ""

    def wait_for(self, sequence: str, timeout: float = 3.0) -> float:
        """Wait until ``sequence`` is the latest ('' = empty); returns its arrival time."""
        with self._cv:
            if not self._cv.wait_for(lambda: self.current == sequence, timeout):
                raise AssertionError(f"expected {sequence!r}, latest is {self.current!r}")
            return self.events[-1][0]


@contextmanager
def rig(
    sequence: str, faults: Faults | None = None, **chain_kwargs: Any
) -> Iterator[tuple[SimChain, Discovery, Watch, str]]:
    channel = _channel()
    with SimChain.open(
        "virtual", channel, sequence, faults=faults, heartbeat_ms=HEARTBEAT_MS, **chain_kwargs
    ) as chain:
        discovery = Discovery(can.Bus(interface="virtual", channel=channel))
        watch = Watch(discovery)
        discovery.start()
        try:
            yield chain, discovery, watch, channel
        finally:
            discovery.close()


# -- encoding and bus load ----------------------------------------------------------------
@pytest.mark.parametrize(
    "msg",
    [
        can.Message(arbitration_id=0x601, data=b"\x40\x18\x10\x01\0\0\0\0", is_extended_id=False),
        can.Message(arbitration_id=0x1ABCDEF0, data=b"", is_extended_id=True),
        can.Message(arbitration_id=0x701, is_remote_frame=True, dlc=1, is_extended_id=False),
        can.Message(
            arbitration_id=0x123,
            data=bytes(range(64)),
            is_fd=True,
            bitrate_switch=True,
            is_extended_id=False,
        ),
    ],
)
def test_frame_encoding_round_trips(msg: can.Message) -> None:
    wire = encode_frame(msg, 0xDEADBEEF)
    assert len(wire) == 10 + (0 if msg.is_remote_frame else len(msg.data))
    sender, back = decode_frame(wire)
    assert sender == 0xDEADBEEF
    assert back.equals(msg, timestamp_delta=None, check_channel=False, check_direction=False)


@pytest.mark.parametrize(
    ("wire", "needle"),
    [
        (b"\x00\x01\x02", "shorter than its 10-byte header"),
        (struct.pack("<BIIB", 0, 1, 0x800, 0), "0x800 does not fit a 11-bit id"),
        (struct.pack("<BIIB", 0, 1, 0x100, 9) + bytes(9), "9 data bytes"),
        (struct.pack("<BIIB", 0x40, 1, 0x100, 0), "format 1 is unknown"),
    ],
)
def test_malformed_wire_frames_are_named(wire: bytes, needle: str) -> None:
    with pytest.raises(CanProtocolError, match=needle):
        decode_frame(wire)


def test_bus_load_matches_the_physics() -> None:
    assert 7000 <= frames_per_second(8) <= 7500
    six = cycle_load(250, 6)
    assert six.frames_per_cycle == 19 and 0.45 < six.load < 0.55
    assert cycle_load(1000, 6).load > 1.0  # 6 joints do not fit a 1 kHz cycle


# -- CANopen conformance, with an independent canopen master --------------------------------
@pytest.fixture
def master() -> Iterator[tuple[SimChain, canopen.Network]]:
    channel = _channel()
    with SimChain.open("virtual", channel, "H2(pivot=-45)-L4(pivot=90,port=330)") as chain:
        network = canopen.Network()
        network.NOTIFIER_CYCLE = 0.05
        network.connect(interface="virtual", channel=channel)
        network.lss.RESPONSE_TIMEOUT = 0.2
        try:
            yield chain, network
        finally:
            network.disconnect()


def test_only_the_first_unconfigured_module_is_reachable(
    master: tuple[SimChain, canopen.Network],
) -> None:
    chain, network = master
    network.lss.send_switch_state_global(network.lss.CONFIGURATION_STATE)
    # canopen's own LSS master: one module answers, with the first module's identity
    assert network.lss.inquire_lss_address(od.CS_INQUIRE_SERIAL_NUMBER) == int(
        chain.modules[0].identity.serial, 16
    )
    assert network.lss.inquire_node_id() == od.NODE_ID_UNCONFIGURED
    network.lss.configure_node_id(7)
    network.lss.send_switch_state_global(network.lss.WAITING_STATE)
    assert _until(lambda: chain.modules[0].node_id == 7)
    assert chain.modules[1].node_id is None
    # module 1 now ignores LSS (pre-operational), module 2 is behind a closed switch
    network.lss.send_switch_state_global(network.lss.CONFIGURATION_STATE)
    assert network.lss.inquire_lss_address(od.CS_INQUIRE_PRODUCT_CODE) == od.PRODUCT_CODES["L"]


def _address_all(network: canopen.Network, n: int) -> None:
    for node_id in range(1, n + 1):
        network.lss.send_switch_state_global(network.lss.CONFIGURATION_STATE)
        network.lss.configure_node_id(node_id)
        network.lss.send_switch_state_global(network.lss.WAITING_STATE)


def test_remote_node_reads_the_object_map(master: tuple[SimChain, canopen.Network]) -> None:
    _chain, network = master
    _address_all(network, 2)
    node = network.add_node(2, od.build_object_dictionary())
    node.nmt.wait_for_heartbeat(timeout=1.0)
    assert node.nmt.state == "PRE-OPERATIONAL"
    assert node.sdo[od.DEVICE_TYPE].raw == od.DEVICE_TYPE_CIA402_SERVO
    assert node.sdo[od.IDENTITY][od.IDENTITY_VENDOR_ID].raw == od.VENDOR_ID
    assert node.sdo[od.IDENTITY][od.IDENTITY_PRODUCT_CODE].raw == od.PRODUCT_CODES["L"]
    assert node.sdo[od.DESCRIPTOR][od.DESCRIPTOR_UNIT_TYPE].raw == 4
    assert node.sdo[od.DESCRIPTOR][od.DESCRIPTOR_PIVOT].raw == 9000
    assert node.sdo[od.DESCRIPTOR][od.DESCRIPTOR_PORT].raw == 33000
    assert node.sdo[od.DESCRIPTOR][od.DESCRIPTOR_LINK_TYPE].raw == od.LINK_PLA_220
    assert node.sdo[od.DEVICE_NAME].raw == "moirs L joint"  # a segmented upload
    assert node.sdo[od.MODES_OF_OPERATION].raw == od.MODE_CSP
    assert node.sdo[od.PRODUCER_HEARTBEAT_TIME].raw == od.DEFAULT_HEARTBEAT_MS
    assert node.sdo[od.TPDO1_MAPPING][1].raw == (od.POSITION_ACTUAL_VALUE << 16) | 32
    assert node.sdo[od.TPDO1_COMMUNICATION][1].raw == od.COB_TPDO1 + 2
    with pytest.raises(canopen.SdoAbortedError):
        node.sdo.upload(0x5FFF, 0)  # not in the dictionary: an abort, not a hang


def test_cia402_state_machine_and_csp_feedback(master: tuple[SimChain, canopen.Network]) -> None:
    _chain, network = master
    _address_all(network, 1)
    node = network.add_node(1, od.build_object_dictionary())
    assert state_of(node.sdo[od.STATUSWORD].raw) is State.SWITCH_ON_DISABLED
    node.nmt.state = "OPERATIONAL"  # PDOs and SYNC count only in NMT Operational
    for controlword in (0x06, 0x07, 0x0F):
        node.sdo[od.CONTROLWORD].raw = controlword
    assert state_of(node.sdo[od.STATUSWORD].raw) is State.OPERATION_ENABLED
    feedback: list[bytes] = []
    network.subscribe(od.COB_TPDO1 + 1, lambda _id, data, _t: feedback.append(bytes(data)))
    network.send_message(od.COB_RPDO1 + 1, struct.pack("<i", 123_456))
    network.sync.transmit()
    assert _until(lambda: bool(feedback))
    assert struct.unpack("<ii", feedback[0])[0] == 123_456
    assert node.sdo[od.POSITION_ACTUAL_VALUE].raw == 123_456


def test_heartbeat_time_written_over_sdo(master: tuple[SimChain, canopen.Network]) -> None:
    _chain, network = master
    _address_all(network, 1)
    node = network.add_node(1, od.build_object_dictionary())
    node.sdo[od.PRODUCER_HEARTBEAT_TIME].raw = 20
    beats: list[float] = []
    network.subscribe(od.COB_HEARTBEAT + 1, lambda _id, _data, stamp: beats.append(stamp))
    assert _until(lambda: len(beats) >= 10, timeout=5.0)
    # 20 ms instead of 100 ms, by the frames' own stamps (a loaded machine delays delivery)
    periods = sorted(b - a for a, b in itertools.pairwise(beats[-8:]))
    assert periods[len(periods) // 2] < 0.06, periods


# -- discovery ----------------------------------------------------------------------------
CHAINS = [
    "L1",
    "H3-L4(port=30)",
    "H1-L3(pivot=90,port=45)-L1",
    "H2(pivot=-45)-H4(pivot=15,port=-60)-L3-L2(pivot=22.5)",
    "H1-H2-H3(port=90)-L4-L1",
    "H1-H2(pivot=90)-H4(pivot=-45,port=330)-L3(port=30)-L4(pivot=45)-L2",
]


@pytest.mark.parametrize("sequence", CHAINS)
def test_enumerates_chains_of_1_to_6_with_twists(sequence: str) -> None:
    with rig(sequence) as (chain, discovery, watch, _):
        watch.wait_for(sequence)
        message = discovery.latest
        assert message is not None
        assert [m.node_id for m in message.modules] == list(range(1, len(chain.modules) + 1))
        assert [m.serial for m in message.modules] == [m.identity.serial for m in chain.modules]
        assert [m.node_id for m in chain.modules] == [m.node_id for m in message.modules]


def test_plug_and_unplug_at_end_and_middle() -> None:
    with rig("H1-H2-L3(pivot=90)-L1") as (chain, _discovery, watch, _):
        watch.wait_for("H1-H2-L3(pivot=90)-L1")
        plugged = time.monotonic()
        chain.plug("L4(port=30)")
        assert watch.wait_for("H1-H2-L3(pivot=90)-L1-L4(port=30)") - plugged < 0.5
        unplugged = time.monotonic()
        chain.unplug(5)
        assert watch.wait_for("H1-H2-L3(pivot=90)-L1") - unplugged < 3 * HEARTBEAT_MS / 1000
        unplugged = time.monotonic()
        chain.unplug(2)  # the middle: the modules behind it leave with it
        assert watch.wait_for("H1") - unplugged < 3 * HEARTBEAT_MS / 1000
        chain.plug("H2(pivot=-45)")
        watch.wait_for("H1-H2(pivot=-45)")
        chain.unplug(1)
        watch.wait_for("")


def _without_changes(message: SequenceMessage | None) -> SequenceMessage | None:
    """The chain a message names, without the words of what changed."""
    return dataclasses.replace(message, changes=()) if message is not None else None


def test_restart_of_discovery_reconstructs_the_sequence() -> None:
    with rig("H1-L3(pivot=90,port=45)-L1") as (_chain, discovery, watch, channel):
        watch.wait_for("H1-L3(pivot=90,port=45)-L1")
        first = discovery.latest
        discovery.close()
        again = Discovery(can.Bus(interface="virtual", channel=channel))
        watch2 = Watch(again)
        again.start()
        try:
            watch2.wait_for("H1-L3(pivot=90,port=45)-L1")
            assert _without_changes(again.latest) == _without_changes(
                first
            )  # same ids, serials and model id
        finally:
            again.close()
        discovery.start = lambda: discovery  # type: ignore[method-assign]  # closed already
        discovery.close = lambda: None  # type: ignore[method-assign]


def test_power_cycle_of_the_chain_is_rediscovered() -> None:
    with rig("H1-L2") as (chain, _discovery, watch, _):
        watch.wait_for("H1-L2")
        chain.power_cycle()  # modules come back without ids and with the same serials
        watch.wait_for("", timeout=2)
        watch.wait_for("H1-L2")
        assert [m.node_id for m in chain.modules] == [1, 2]


def test_silent_heartbeat_is_checked_and_a_hung_module_cuts_the_chain() -> None:
    with rig("H1-H2-L1") as (chain, _discovery, watch, _):
        watch.wait_for("H1-H2-L1")
        chain.modules[1].stop_heartbeat()
        time.sleep(4 * HEARTBEAT_MS / 1000)
        assert watch.current == "H1-H2-L1"  # it still answers SDO: logged, kept
        chain.modules[1].muted = True
        watch.wait_for("H1", timeout=1)


def test_malformed_frames_and_bus_errors_do_not_stop_discovery() -> None:
    with rig("H1-L1") as (_chain, discovery, watch, channel):
        watch.wait_for("H1-L1")
        with can.Bus(interface="virtual", channel=channel) as rogue:
            for can_id, data in [
                (od.COB_LSS_RX, b"\x50"),
                (od.COB_HEARTBEAT + 1, b""),
                (od.COB_SDO_TX + 1, b"\x43"),
                (od.COB_HEARTBEAT + 9, b"\x05\x05"),
            ]:
                rogue.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=False))
        time.sleep(0.1)
        assert discovery.scanner.malformed + discovery.scanner.lss.malformed >= 3
        assert discovery._thread is not None and discovery._thread.is_alive()
        assert watch.current == "H1-L1"


def test_frame_delay_is_tolerated() -> None:
    with rig("H1-L3(pivot=90)-L1", Faults(delay_s=0.003)) as (_c, _d, watch, _):
        watch.wait_for("H1-L3(pivot=90)-L1")


def test_two_percent_frame_loss_exact_in_100_of_100_trials() -> None:
    sequence = "H1-H4(pivot=-45,port=30)-L3(pivot=90)"
    channel = _channel()
    faults = Faults(drop_rate=0.02, seed=2026)
    exact = 0
    with SimChain.open("virtual", channel, sequence, faults=faults) as chain:
        for _trial in range(100):
            chain.power_cycle()
            discovery = Discovery(can.Bus(interface="virtual", channel=channel))
            watch = Watch(discovery)
            discovery.start()
            try:
                watch.wait_for(sequence, timeout=3)
                exact += 1
            finally:
                discovery.close()
    assert exact == 100
    assert chain.frames_dropped > 100  # the faults did bite


@pytest.mark.parametrize(
    ("call", "needle"),
    [
        (lambda c: c.unplug(3), r"unplug position 3 is not on the chain \(expected 1..1\)"),
        (lambda c: c.plug("L5"), "L5"),
    ],
)
def test_bad_simulator_calls_name_the_value(
    call: Callable[[SimChain], object], needle: str
) -> None:
    bus = can.Bus(interface="virtual", channel=_channel())
    with SimChain(bus, "H1") as chain, pytest.raises(ValueError, match=needle):
        call(chain)
    with pytest.raises(ValueError, match="drop_rate must be in"):
        Faults(drop_rate=1.5)
