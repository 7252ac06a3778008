"""The ``zenoh`` python-can interface between buses, as separate processes would use it.

Each bus opens its own Zenoh client session to the test router, so frames really cross it.
"""

from __future__ import annotations

import threading
import time

import can
import canopen
import numpy as np
import pytest
import zenoh

from common.canbus import cia402
from common.canbus import objects as od
from common.canbus.frames import RECORD, FrameBatch, decode_payload, encode_frame, records
from common.canbus.functions import filters_for, function_of, functions_for_filters
from common.canbus.zenoh_bus import ZenohBus


def _bus(router, channel: str, **kwargs) -> can.BusABC:  # type: ignore[no-untyped-def]
    return can.Bus(interface="zenoh", channel=channel, zenoh_connect=router.endpoint, **kwargs)


def _wait_linked(a: can.BusABC, b: can.BusABC) -> None:
    """Until a frame from ``a`` reaches ``b``: subscriptions take a moment to propagate."""
    for _ in range(200):
        a.send(can.Message(arbitration_id=0x7FF, data=b"", is_extended_id=False))
        if b.recv(0.01) is not None:
            while b.recv(0.05) is not None:
                pass
            return
    pytest.fail("the two buses never linked")


def test_entry_point_frames_and_receive_own_messages(zenoh_router) -> None:  # type: ignore[no-untyped-def]
    with (
        _bus(zenoh_router, "moirs/test/can-own") as plain,
        _bus(zenoh_router, "moirs/test/can-own", receive_own_messages=True) as echoing,
    ):
        assert isinstance(plain, ZenohBus)
        _wait_linked(plain, echoing)
        _wait_linked(echoing, plain)
        while plain.recv(0.05) is not None:
            pass
        while echoing.recv(0.05) is not None:
            pass

        frame = can.Message(arbitration_id=0x181, data=bytes(range(8)), is_extended_id=False)
        plain.send(frame)
        got = echoing.recv(2.0)
        assert (
            got is not None and got.arbitration_id == 0x181 and bytes(got.data) == bytes(range(8))
        )
        assert got.is_rx
        assert plain.recv(0.2) is None, "a bus without receive_own_messages got its own frame"

        echoing.send(can.Message(arbitration_id=0x201, data=b"\x01\x02", is_extended_id=False))
        own = echoing.recv(2.0)
        assert own is not None and own.arbitration_id == 0x201 and not own.is_rx
        other = plain.recv(2.0)
        assert other is not None and other.arbitration_id == 0x201 and other.is_rx


def test_extended_ids_and_separate_channels(zenoh_router) -> None:  # type: ignore[no-untyped-def]
    with (
        _bus(zenoh_router, "moirs/test/can-a") as a,
        _bus(zenoh_router, "moirs/test/can-a") as b,
        _bus(zenoh_router, "moirs/test/can-b") as elsewhere,
    ):
        _wait_linked(a, b)
        a.send(can.Message(arbitration_id=0x1ABCDE01, data=b"\xff", is_extended_id=True))
        got = b.recv(2.0)
        assert got is not None and got.is_extended_id and got.arbitration_id == 0x1ABCDE01
        assert elsewhere.recv(0.2) is None


def test_bad_channel_is_named(zenoh_router) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(can.CanInitializationError, match="moirs/test/\\*"):
        _bus(zenoh_router, "moirs/test/*")


# -- issue 22: one key per CAN function, filters, batches, taps ---------------------------
class Raw:
    """Every sample under ``channel`` (bare key and function keys), as Zenoh delivers it."""

    def __init__(self, router, channel: str) -> None:  # type: ignore[no-untyped-def]
        self.session = zenoh.open(router.client_config())
        self.samples: list[tuple[str, bytes]] = []
        self._lock = threading.Lock()
        # ``a/**`` matches ``a`` itself too
        self._sub = self.session.declare_subscriber(f"{channel}/**", self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        with self._lock:
            self.samples.append((str(sample.key_expr), sample.payload.to_bytes()))

    def wait(self, n: int, timeout_s: float = 5.0) -> list[tuple[str, bytes]]:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self._lock:
                if len(self.samples) >= n:
                    return list(self.samples)
            time.sleep(0.005)
        pytest.fail(f"expected {n} samples, got {self.samples}")

    def close(self) -> None:
        self.session.close()


def _drain(bus: can.BusABC) -> None:
    while bus.recv(0.05) is not None:
        pass


def _link(sender: can.BusABC, receiver: can.BusABC, can_id: int) -> None:
    """Until a frame of ``can_id`` from ``sender`` reaches ``receiver``, then nothing queued."""
    for _ in range(200):
        sender.send(can.Message(arbitration_id=can_id, data=b"", is_extended_id=False))
        if receiver.recv(0.01) is not None:
            _drain(receiver)
            return
    pytest.fail("the two buses never linked")


def test_functions_of_identifiers_and_filters() -> None:
    assert [function_of(i) for i in (0x000, 0x080, 0x081, 0x181, 0x2FF, 0x57F)] == [
        "nmt", "pdo", "emcy", "pdo", "pdo", "pdo",
    ]  # fmt: skip
    assert [function_of(i) for i in (0x581, 0x601, 0x701, 0x7E4, 0x7E5, 0x100)] == [
        "sdo", "sdo", "nmt", "lss", "lss", "other",
    ]  # fmt: skip
    assert function_of(0x181, extended=True) == "other"
    discovery = filters_for("nmt", "emcy", "sdo", "lss")
    assert functions_for_filters(discovery) == {"nmt", "emcy", "sdo", "lss"}
    # the filters are exact: every id of the four functions, no other
    bus = can.Bus(interface="virtual", channel="functions", can_filters=discovery)
    try:
        ok = [
            i
            for i in range(0x800)
            if bus._matches_filters(can.Message(arbitration_id=i, is_extended_id=False))
        ]
    finally:
        bus.shutdown()
    assert ok == [i for i in range(0x800) if function_of(i) in {"nmt", "emcy", "sdo", "lss"}]
    assert functions_for_filters([{"can_id": 0x701, "can_mask": 0x7FF, "extended": False}]) == {
        "nmt"
    }
    assert functions_for_filters(None) == {"nmt", "emcy", "pdo", "sdo", "lss", "other"}
    with pytest.raises(ValueError, match="'pd' is unknown"):
        filters_for("pd")


def test_a_filtered_bus_subscribes_only_to_its_functions(zenoh_router) -> None:  # type: ignore[no-untyped-def]
    channel = "moirs/test/can-fn"
    raw = Raw(zenoh_router, channel)
    with (
        _bus(zenoh_router, channel) as master,
        _bus(zenoh_router, channel, can_filters=filters_for("nmt", "sdo")) as discovery,
    ):
        assert discovery.functions == ("nmt", "sdo")
        assert master.functions == ("emcy", "lss", "nmt", "other", "pdo", "sdo")
        _link(master, discovery, 0x701)
        raw.samples.clear()
        master.send(can.Message(arbitration_id=0x181, data=bytes(8), is_extended_id=False))
        master.send(can.Message(arbitration_id=0x702, data=b"\x05", is_extended_id=False))
        master.send(can.Message(arbitration_id=0x581, data=bytes(8), is_extended_id=False))
        assert [key for key, _ in raw.wait(3)] == [
            f"{channel}/pdo",
            f"{channel}/nmt",
            f"{channel}/sdo",
        ]
        got = [discovery.recv(2.0) for _ in range(2)]
        # order is kept per function key, not across keys
        assert sorted(m.arbitration_id for m in got if m is not None) == [0x581, 0x702]
        assert discovery.recv(0.2) is None, "a bus filtered for NMT and SDO got a PDO"
        # python-can filters still apply exactly within a function's key
        discovery.set_filters([{"can_id": 0x701, "can_mask": 0x7FF, "extended": False}])
        assert discovery.functions == ("nmt",)
        master.send(can.Message(arbitration_id=0x702, data=b"\x05", is_extended_id=False))
        master.send(can.Message(arbitration_id=0x701, data=b"\x05", is_extended_id=False))
        heard = discovery.recv(2.0)
        assert heard is not None and heard.arbitration_id == 0x701
    raw.close()


def test_a_cycle_is_one_sample_and_reads_back_frame_by_frame(zenoh_router) -> None:  # type: ignore[no-untyped-def]
    channel = "moirs/test/can-batch"
    raw = Raw(zenoh_router, channel)
    with _bus(zenoh_router, channel) as master, _bus(zenoh_router, channel) as drive:
        _link(master, drive, 0x7FF)
        raw.samples.clear()
        targets = np.array([1_000, -2_000, 3_000], dtype="<i4").view(np.uint8).reshape(3, 4)
        cycle = np.concatenate(
            (records([0x201, 0x202, 0x203], targets, 4), records([0x80], np.zeros((1, 0)), 0))
        )
        master.send_records(cycle)
        [(key, payload)] = raw.wait(1)
        assert key == f"{channel}/pdo"
        sender, frames = decode_payload(payload)
        assert sender == master.sender_id and isinstance(frames, np.ndarray)
        assert frames["id"].tolist() == [0x201, 0x202, 0x203, 0x80]
        got = [drive.recv(2.0) for _ in range(4)]
        assert [m.arbitration_id for m in got if m is not None] == [0x201, 0x202, 0x203, 0x80]
        assert [bytes(m.data) for m in got if m is not None] == [
            *(bytes(t) for t in targets),
            b"",
        ]
        time.sleep(0.1)
        assert len(raw.samples) == 1, "a cycle's RPDOs and SYNC took more than one sample"
        # frames of two functions: one sample per function, in order
        mixed = records([0x201, 0x701], np.zeros((2, 1), dtype=np.uint8), 1)
        master.send_records(mixed)
        assert [key for key, _ in raw.wait(3)[1:]] == [f"{channel}/pdo", f"{channel}/nmt"]
    raw.close()


def test_a_tap_gets_its_frames_in_one_call_and_recv_the_rest(zenoh_router) -> None:  # type: ignore[no-untyped-def]
    channel = "moirs/test/can-tap"
    with _bus(zenoh_router, channel) as drives, _bus(zenoh_router, channel) as master:
        calls: list[FrameBatch] = []
        master.tap([0x181, 0x182], calls.append)
        with pytest.raises(ValueError, match=r"\[385\] are tapped already"):
            master.tap([0x181], calls.append)
        _link(drives, master, 0x701)
        tpdos = records([0x181, 0x701, 0x182], np.arange(24, dtype=np.uint8).reshape(3, 8), 8)
        drives.send_records(tpdos)  # pdo, nmt, pdo: three samples
        drives.send_records(tpdos[[0, 2]])  # one sample, both tapped
        other = master.recv(5.0)  # the tap is called by the reader, as the frames come
        assert other is not None and other.arbitration_id == 0x701
        deadline = time.monotonic() + 5
        while len(calls) < 3 and time.monotonic() < deadline:
            assert master.recv(0.05) is None, "a tapped frame also reached recv"
        assert [c.frames["id"].tolist() for c in calls] == [[0x181], [0x182], [0x181, 0x182]]
        # (the pdo key's samples keep their order; the nmt frame may come before or after)
        assert all(c.sender == drives.sender_id for c in calls)
        assert calls[2].frames["data"][1].tolist() == list(range(16, 24))
        # a single frame of a tapped id (a per-frame sender) goes to the tap too
        drives.send(can.Message(arbitration_id=0x182, data=bytes(8), is_extended_id=False))
        deadline = time.monotonic() + 5
        while len(calls) < 4 and time.monotonic() < deadline:
            assert master.recv(0.05) is None
        assert calls[3].frames["id"].tolist() == [0x182]


def test_a_tap_on_arrival_is_called_without_a_reader(zenoh_router) -> None:  # type: ignore[no-untyped-def]
    """``on_arrival=True`` (the actuator bus's TPDOs): the call is made as each sample
    arrives, by a thread that is not the reader's, with nobody calling ``recv``; in the
    order of the key's samples. The other frames still wait for ``recv``. Once untapped,
    no more calls."""
    channel = "moirs/test/can-arrival"
    with _bus(zenoh_router, channel) as drives, _bus(zenoh_router, channel) as master:
        calls: list[tuple[list[int], int, str]] = []
        heard = threading.Event()

        def on_tpdos(batch: FrameBatch) -> None:
            first = int(batch.frames["data"][0][0])
            calls.append((batch.frames["id"].tolist(), first, threading.current_thread().name))
            heard.set()

        tap = master.tap([0x181, 0x182], on_tpdos, on_arrival=True)
        _link(drives, master, 0x701)
        for k in range(20):
            data = np.full((2, 8), k, dtype=np.uint8)
            drives.send_records(records([0x181, 0x182], data, 8))
        drives.send(can.Message(arbitration_id=0x701, data=b"\x05", is_extended_id=False))
        deadline = time.monotonic() + 5
        while len(calls) < 20 and time.monotonic() < deadline:
            heard.wait(0.05)  # nobody reads the bus meanwhile
        assert [c[:2] for c in calls] == [([0x181, 0x182], k) for k in range(20)]
        assert threading.current_thread().name not in {c[2] for c in calls}
        other = master.recv(5.0)  # the heartbeat waited for a reader
        assert other is not None and other.arbitration_id == 0x701
        master.untap(tap)
        drives.send_records(records([0x181], np.zeros((1, 8), dtype=np.uint8), 8))
        got = master.recv(5.0)  # untapped: the frame is an ordinary one now, and no call
        assert got is not None and got.arbitration_id == 0x181 and len(calls) == 20


def test_own_frames_are_told_from_another_masters(zenoh_router, zenoh_session) -> None:  # type: ignore[no-untyped-def]
    """A bus sharing its service's session drops its own cycle by sender id, and still gets
    another master's RPDOs and SYNC (the bus's intruder check needs them)."""
    channel = "moirs/test/can-foreign"
    session = zenoh_session()
    with (
        can.Bus(interface="zenoh", channel=channel, zenoh_session=session) as bus,
        _bus(zenoh_router, channel) as intruder,
    ):
        _link(intruder, bus, 0x7FF)
        bus.send_records(records([0x201, 0x80], np.zeros((2, 0)), 0))
        assert bus.recv(0.3) is None, "the bus received its own cycle"
        intruder.send_records(records([0x201, 0x80], np.zeros((2, 4), dtype=np.uint8), 4))
        got = [bus.recv(2.0) for _ in range(2)]
        assert [(m.arbitration_id, m.is_rx) for m in got if m is not None] == [
            (0x201, True),
            (0x80, True),
        ]


def test_a_bus_alone_on_a_shared_session_is_not_given_local_frames(
    zenoh_router, zenoh_session
) -> None:  # type: ignore[no-untyped-def]
    """``local_buses=False`` (every moirs service): the session's local samples on the
    channel are not delivered, so its own cycle never wakes it; remote frames still are. By
    default a bus on a shared session hears another local bus there."""
    channel = "moirs/test/can-alone"
    session = zenoh_session()
    with (
        can.Bus(interface="zenoh", channel=channel, zenoh_session=session) as local_peer,
        can.Bus(
            interface="zenoh", channel=channel, zenoh_session=session, local_buses=False
        ) as alone,
        can.Bus(interface="zenoh", channel=channel, zenoh_session=session) as default,
        _bus(zenoh_router, channel) as remote,
    ):
        _link(remote, alone, 0x7FF)
        _drain(default)
        local_peer.send(can.Message(arbitration_id=0x123, data=b"\x01", is_extended_id=False))
        heard = default.recv(2.0)
        assert heard is not None and heard.arbitration_id == 0x123  # local delivery is on
        assert alone.recv(0.3) is None, "a local frame reached the bus that is alone"
        remote.send(can.Message(arbitration_id=0x124, data=b"\x02", is_extended_id=False))
        got = alone.recv(2.0)
        assert got is not None and (got.arbitration_id, bytes(got.data)) == (0x124, b"\x02")


def test_the_single_key_contract_still_works(zenoh_router) -> None:  # type: ignore[no-untyped-def]
    """Frames on the bare ``.../can`` key (moirs before issue 22) are received, and a
    ``single_key`` bus sends there, one frame per sample."""
    channel = "moirs/test/can-old"
    raw = Raw(zenoh_router, channel)
    with (
        _bus(zenoh_router, channel) as new,
        _bus(zenoh_router, channel, single_key=True) as old,
    ):
        _link(old, new, 0x7FF)
        raw.samples.clear()
        old.send_records(records([0x181, 0x182], np.zeros((2, 8), dtype=np.uint8), 8))

        def tpdo_keys() -> list[str]:
            return [k for k, p in raw.samples if decode_payload(p)[1].arbitration_id < 0x200]

        deadline = time.monotonic() + 5
        while len(tpdo_keys()) < 2 and time.monotonic() < deadline:
            time.sleep(0.005)
        assert tpdo_keys() == [channel, channel]
        got = [new.recv(2.0) for _ in range(2)]
        assert [m.arbitration_id for m in got if m is not None] == [0x181, 0x182]
        # a legacy sender: a format-0 frame put straight on the bare key
        frame = can.Message(arbitration_id=0x701, data=b"\x05", is_extended_id=False)
        raw.session.put(channel, encode_frame(frame, 0x12345678))
        heard = new.recv(2.0)
        assert heard is not None and heard.arbitration_id == 0x701 and bytes(heard.data) == b"\x05"
        raw.session.put(f"{channel}/pdo", b"\x40\x01\x00\x00\x00\x02\x00" + bytes(5))
        deadline = time.monotonic() + 2
        while new.malformed == 0 and time.monotonic() < deadline:  # type: ignore[attr-defined]
            time.sleep(0.01)
        assert new.malformed == 1  # type: ignore[attr-defined]
    raw.close()


def test_the_sim_answers_a_cycle_with_one_sample_of_tpdos(zenoh_router) -> None:  # type: ignore[no-untyped-def]
    """SimChain on the zenoh interface: RPDO1s + SYNC in one sample, every TPDO of the chain
    back in one sample, the targets reached."""
    from simulator.chain import SimChain

    channel = "moirs/test/can-sim"
    with SimChain.open(
        "zenoh", channel, "H1-L3", bus_kwargs={"zenoh_connect": zenoh_router.endpoint}
    ) as chain:
        network = canopen.Network()
        network.NOTIFIER_CYCLE = 0.05
        network.connect(interface="zenoh", channel=channel, zenoh_connect=zenoh_router.endpoint)
        master = network.bus
        try:
            network.lss.RESPONSE_TIMEOUT = 0.5
            for node_id in (1, 2):
                network.lss.send_switch_state_global(network.lss.CONFIGURATION_STATE)
                network.lss.configure_node_id(node_id)
                network.lss.send_switch_state_global(network.lss.WAITING_STATE)
            nodes = [network.add_node(i, od.build_object_dictionary()) for i in (1, 2)]
            for node in nodes:
                node.sdo.RESPONSE_TIMEOUT = 1.0
                node.nmt.state = "OPERATIONAL"
                for word in (0x06, 0x07, 0x0F):  # shutdown, switch on, enable operation
                    node.sdo[od.CONTROLWORD].raw = word
            batches: list[FrameBatch] = []
            master.tap([0x181, 0x182, 0x281, 0x282], batches.append)
            targets = np.array([250_000, -125_000], dtype="<i4")
            cycle = np.concatenate(
                (
                    records([0x201, 0x202], targets.view(np.uint8).reshape(2, 4), 4),
                    records([0x80], np.zeros((1, 0)), 0),
                )
            )
            deadline = time.monotonic() + 5
            reached = None
            while time.monotonic() < deadline:
                master.send_records(cycle)
                time.sleep(0.02)
                full = [b for b in batches if len(b.frames) == 4]
                if full:
                    rows = full[-1].frames
                    pos = rows[rows["id"] < 0x200]["data"].view("<i4")[:, 0].tolist()
                    if pos == targets.tolist():
                        reached = rows
                        break
            assert reached is not None, f"the targets were not reached: {batches[-1:]}"
            assert reached.dtype == RECORD
            assert reached["id"].tolist() == [0x181, 0x281, 0x182, 0x282]
            status = np.ascontiguousarray(reached["data"][[1, 3], 2:4]).view("<u2")[:, 0]
            assert ((status & 0x6F) == 0x27).all()  # Operation enabled
            assert all(len(b.frames) == 4 for b in batches), "TPDOs came in more than one sample"
            # A controlword in the cycle's sample counts at that sample's SYNC: node 1's quick
            # stop shows in its answer to that very SYNC (they are handled on one thread)
            seen = len(batches)
            quick_stop = records([0x301], np.array([[0x02, 0x00]], dtype=np.uint8), 2)
            master.send_records(np.concatenate((quick_stop, records([0x80], np.zeros((1, 0)), 0))))
            deadline = time.monotonic() + 5
            while len(batches) == seen and time.monotonic() < deadline:
                time.sleep(0.005)
            answer = batches[seen].frames
            status = np.ascontiguousarray(answer["data"][[1, 3], 2:4]).view("<u2")[:, 0]
            stopped = cia402.statusword_of(cia402.State.QUICK_STOP_ACTIVE) & 0x6F
            assert (status & 0x6F).tolist() == [stopped, 0x27], status
        finally:
            network.disconnect()
        assert chain.frames_out >= 4


def test_the_bus_unpacks_a_cycle_of_tpdos_whole_or_in_parts(zenoh_router) -> None:  # type: ignore[no-untyped-def]
    """DriveBus on the zenoh interface: a whole cycle (one sample) and the same values in two
    samples give the same feedback, one joint state per complete cycle."""
    from services.actuator_bus.drives import DriveBus
    from services.actuator_bus.limits import bus_model

    channel = "moirs/test/can-master"
    with _bus(zenoh_router, channel) as drives_side, _bus(zenoh_router, channel) as master_can:
        got: list[tuple[np.ndarray, np.ndarray, np.ndarray, int]] = []
        master = DriveBus(
            master_can,
            on_feedback=lambda fb: got.append(
                (fb.position.copy(), fb.velocity.copy(), fb.statusword.copy(), fb.stamp_ns)
            ),
        )
        try:
            master.attach(bus_model("m-test", "H1-L3"))
            q, v, sw = [150_000, -70_000], [1_000, -2_000], [0x1237, 0x1237]
            pos = np.array(list(zip(q, v, strict=True)), dtype="<i4").view(np.uint8)
            ts = np.zeros(2, dtype=[("t", "<i2"), ("s", "<u2")])
            ts["t"], ts["s"] = [10, -20], sw
            tpdo1 = records([0x181, 0x182], pos.reshape(2, 8), 8)
            tpdo2 = records([0x281, 0x282], ts.view(np.uint8).reshape(2, 4), 4)
            whole = np.concatenate((tpdo1, tpdo2))[[0, 2, 1, 3]]  # as the simulator sends
            for _ in range(500):  # until the subscriptions have propagated
                drives_side.send_records(whole)
                time.sleep(0.01)
                if got:
                    break
            time.sleep(0.3)
            got.clear()
            cycles = master.feedback.cycles
            drives_side.send_records(tpdo1)  # the same cycle in two samples
            drives_side.send_records(tpdo2)
            drives_side.send_records(whole)
            deadline = time.monotonic() + 5
            while len(got) < 2 and time.monotonic() < deadline:
                time.sleep(0.005)
            time.sleep(0.1)
            assert len(got) == 2
            for position, velocity, status, stamp_ns in got:
                assert position.tolist() == [0.15, -0.07]
                assert velocity.tolist() == [0.001, -0.002]
                assert status.tolist() == sw and stamp_ns > 0
            assert master.feedback.cycles == cycles + 2
            assert master.feedback.effort[1] < 0  # torque -20 ‰ of the L's rated torque
        finally:
            master.close()


def test_the_sim_sends_a_tick_of_heartbeats_in_one_sample(zenoh_router, zenoh_session) -> None:  # type: ignore[no-untyped-def]
    """The simulated modules' heartbeats share a clock: one sample per tick on ``nmt`` with
    every configured module's frame; a module that stops its heartbeat leaves the sample;
    with a fault injected, the frames go one by one through it (simulator/periodic.py)."""
    from simulator.chain import Faults, SimChain

    channel = "moirs/test/can-heartbeats"
    ticks: list[list[int]] = []
    cv = threading.Condition()

    def on_sample(sample: zenoh.Sample) -> None:
        _, frame = decode_payload(sample.payload.to_bytes())
        ids = [frame.arbitration_id] if isinstance(frame, can.Message) else frame["id"].tolist()
        with cv:
            ticks.append(sorted(ids))
            cv.notify_all()

    def wait_for_ticks(n: int, ids: list[int], one_each: bool = False) -> None:
        """Until the last ``n`` samples hold exactly ``ids`` each (``one_each``: one frame
        each, together ``ids``)."""

        def seen() -> bool:
            last = ticks[-n:]
            if len(last) < n:
                return False
            if one_each:
                return all(len(t) == 1 for t in last) and sorted({t[0] for t in last}) == ids
            return all(t == ids for t in last)

        with cv:
            assert cv.wait_for(seen, timeout=10.0), f"expected {ids}, got {ticks[-8:]}"

    sub = zenoh_session().declare_subscriber(f"{channel}/nmt", on_sample)
    with SimChain.open(
        "zenoh", channel, "H1-L3-L1", heartbeat_ms=50,
        bus_kwargs={"zenoh_connect": zenoh_router.endpoint},
    ) as chain:  # fmt: skip
        network = canopen.Network()
        network.connect(interface="zenoh", channel=channel, zenoh_connect=zenoh_router.endpoint)
        try:
            network.lss.RESPONSE_TIMEOUT = 0.5
            for node_id in (1, 2, 3):
                network.lss.send_switch_state_global(network.lss.CONFIGURATION_STATE)
                network.lss.configure_node_id(node_id)
                network.lss.send_switch_state_global(network.lss.WAITING_STATE)
            wait_for_ticks(5, [0x701, 0x702, 0x703])  # one sample a tick, all three in it
            chain.modules[1].stop_heartbeat()
            wait_for_ticks(5, [0x701, 0x703])
            chain.faults = Faults(delay_s=0.001)  # through the delay line, frame by frame
            wait_for_ticks(6, [0x701, 0x703], one_each=True)
        finally:
            network.disconnect()
    sub.undeclare()


def test_a_full_receive_queue_drops_the_oldest_and_counts_it(zenoh_router) -> None:  # type: ignore[no-untyped-def]
    """An rx overrun, as on a controller whose reader falls behind: the newest frames kept,
    in order, and each drop counted."""
    channel = "moirs/test/can-overrun"
    with _bus(zenoh_router, channel) as sender, _bus(zenoh_router, channel) as receiver:
        _link(sender, receiver, 0x123)
        receiver.RX_QUEUE_SIZE = 4  # type: ignore[attr-defined]
        for i in range(10):
            sender.send(can.Message(arbitration_id=0x123, data=bytes([i]), is_extended_id=False))
        deadline = time.monotonic() + 10
        while receiver.overruns < 6 and time.monotonic() < deadline:  # type: ignore[attr-defined]
            time.sleep(0.005)  # the poll interval of this wait
        assert receiver.overruns == 6  # type: ignore[attr-defined]
        got = [receiver.recv(1.0) for _ in range(4)]
        assert [m.data[0] for m in got if m is not None] == [6, 7, 8, 9]
        assert receiver.recv(0.05) is None
