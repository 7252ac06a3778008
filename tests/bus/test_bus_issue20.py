"""Issue 20's repros on the rig (tests/bus_rig.py: router, simulated chain with dynamics, real
discovery and bus): the stop always stops, latched and first in line; limits from the wire are
refused whole; a bring-up that fails mid-motion stops smoothly; another master is an alarm;
both command keys answer queries with an Ack. The tests run in order on one rig."""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Iterator

import can
import numpy as np
import pytest

from common.canbus.cia402 import State
from common.canbus.objects import COB_RPDO1, COB_SYNC, POSITION_UNITS_PER_RAD
from common.fabric import keys
from common.fabric.messages import ModelInfo, Sequence, ServiceStatus, Stop, Trajectory
from common.fabric.service import command, request
from common.fabric.zenoh_conf import free_tcp_port
from common.model.sequence import model_id, parse_sequence
from services.actuator_bus.limits import bus_model
from services.actuator_bus.service import gateway_args
from tests.bus_rig import CYCLE_HZ, Rig, make_rig, ruckig_trajectory, wait_ready
from tests.conftest import wait_for

ROBOT = "abissue20"
SEQUENCE = "H1-L3(pivot=90)-L3"
NAMES = ("joint_1", "joint_2", "joint_3")
HW = bus_model("x", SEQUENCE).hardware
H_VELOCITY = HW[0].velocity_rad_s


@pytest.fixture(scope="module")
def rig(zenoh_router) -> Iterator[Rig]:
    with make_rig(zenoh_router, ROBOT, SEQUENCE) as r:
        wait_ready(r, 20.0)
        yield r


def _q(rig: Rig) -> list[float]:
    return list(rig.joint_state()["position"])


def _move(rig: Rig, dq: float, v_max: float = 0.6):  # type: ignore[no-untyped-def]
    q0 = _q(rig)
    return ruckig_trajectory(rig.status().model_id, q0, [q0[0] + dq, *q0[1:]], v_max=v_max)


def _rpdo_node1_since(rig: Rig, t_mono: float) -> np.ndarray:
    wall = time.time() - (time.monotonic() - t_mono)
    return np.array([x for t, n, x in list(rig.rpdo) if n == 1 and t > wall])


def _assert_smooth(targets: np.ndarray) -> None:
    """The RPDO1 targets of joint 1: velocity and acceleration within the hardware's."""
    quantum = 2e-6 * CYCLE_HZ
    v = np.diff(targets) * CYCLE_HZ
    a = np.diff(v) * CYCLE_HZ
    assert np.abs(v).max() <= H_VELOCITY * 1.0001 + quantum
    assert np.abs(a).max() <= HW[0].acceleration_rad_s2 * 1.01 + quantum * CYCLE_HZ * 2


def test_the_bus_reports_ready_with_its_cycle_timing(rig: Rig) -> None:
    status = request(
        rig.client, keys.service_status(ROBOT, "actuator_bus"), ServiceStatus, timeout_s=5.0
    )
    assert status.state == "ready" and status.model_id == rig.status().model_id
    assert {"cycles", "missed_cycles", "lateness_p50_us", "lateness_p99_us"} <= set(status.details)
    assert status.details["cycle_hz"] == CYCLE_HZ

    # since bring-up, not since the last refresh (each refresh started the count again)
    def cycles() -> int:
        key = keys.service_status(ROBOT, "actuator_bus")
        return int(request(rig.client, key, ServiceStatus, timeout_s=5.0).details["cycles"])

    first = cycles()
    wait_for(lambda: cycles() >= first + 3 * CYCLE_HZ, 20.0, "three seconds of cycles counted")


def test_both_commands_answer_a_query_with_an_ack(rig: Rig) -> None:
    trajectory, path = _move(rig, 0.4)
    # a query reaches the bus alone: what it accepts is put on bus/accepted, for the
    # recorder and the viewer; a refused one is not
    accepted: list[Trajectory] = []
    sub = rig.client.declare_subscriber(
        keys.bus_accepted(ROBOT),
        lambda sample: accepted.append(Trajectory.from_json(sample.payload.to_bytes())),
    )
    ack = command(rig.client, keys.bus_trajectory(ROBOT), trajectory, timeout_s=10.0)
    assert ack.accepted, ack
    wait_for(lambda: bool(accepted), 10.0, "the accepted trajectory on bus/accepted")
    assert accepted[0].points == trajectory.points
    assert ack.details["duration_s"] == pytest.approx(path.duration, abs=0.5)
    wait_for(lambda: np.abs(rig.joint_state()["velocity"]).max() > 0.3, 5.0, "0.3 rad/s")
    t_stop = time.monotonic()
    stop = command(rig.client, keys.bus_stop(ROBOT), Stop("query"), timeout_s=5.0)
    assert stop.accepted and stop.details["state"] == "stopping"
    assert 0.0 < stop.details["time_to_rest_s"] < 1.0
    _, idle = rig.wait_status(lambda s: s.state == "idle", 5.0, t_stop)
    assert idle.reason.startswith("stopped")
    far, _ = _move(rig, 0.3)
    shifted = type(far)(
        far.model_id,
        far.joint_names,
        tuple(type(p)(p.t, (p.q[0] + 0.2, *p.q[1:]), p.v, p.a) for p in far.points),
    )  # starts 0.2 rad from the arm
    refused = command(rig.client, keys.bus_trajectory(ROBOT), shifted, timeout_s=10.0)
    assert not refused.accepted and "start" in refused.reason
    assert refused.details["refusal"]["quantity"] == "start offset"
    sub.undeclare()
    assert len(accepted) == 1, "a refused trajectory was put on bus/accepted"


def test_a_trajectory_put_just_before_a_stop_never_starts_after_it(rig: Rig) -> None:
    """Issue 20 row 3: it started 11, 53 and 449 ms after the stop; in CI once 8 ms after it,
    because zenoh-python ran each key's callback on a thread of its own and the stop took the
    lower number. Now it is cancelled (refused without being decoded) or, if it was checked
    before the stop arrived, the stop stops it; nothing starts after the stop. No sleep: each
    round waits for the trajectory's own outcome (cancelled, or stopped while executing)."""
    cancelled = 0
    for _ in range(12):
        trajectory, _ = _move(rig, 0.3)
        t0 = rig.send(trajectory)
        rig.put(keys.bus_stop(ROBOT), Stop("right after"))
        t_stop, _ = rig.wait_status(
            lambda s: "right after" in s.reason or "cancelled" in s.reason, 10.0, t0
        )
        t_end, outcome = rig.wait_status(
            lambda s: (
                "cancelled" in s.reason
                or s.state in ("stopping", "fault")
                or s.reason.startswith("stopped")
            ),  # a stop within a cycle or two says no "stopping"
            10.0,
            t0,
        )
        rig.wait_status(lambda s: s.state == "idle", 5.0, max(t_stop, t_end))
        with rig.lock:
            seen = [(round(t - t0, 3), s.state, s.reason[:60]) for t, s in rig.statuses if t >= t0]
            started = [t for t, s in rig.statuses if t >= t0 and s.state == "executing"]
        assert outcome.state != "fault", seen
        assert all(t < t_stop for t in started), seen  # executing only before the stop's word
        cancelled += "cancelled" in outcome.reason
        assert rig.status().state == "idle"
    assert cancelled >= 1  # at least once it never even started


@pytest.mark.parametrize("value", [0.0, 1e-9, -1.0])
def test_zero_tiny_or_negative_limits_are_refused_and_the_stop_still_stops(
    rig: Rig, value: float
) -> None:
    """Issue 20 row 1: the stop used to raise and be lost; with 0.01 rad/s² it coasted 3 s."""
    trajectory, _ = _move(rig, -0.5 if _q(rig)[0] > 0 else 0.5, v_max=H_VELOCITY)
    t0 = rig.send(trajectory)
    rig.wait_status(lambda s: s.state == "executing", 10.0, t0)
    wait_for(lambda: np.abs(rig.joint_state()["velocity"]).max() > 0.3, 5.0, "0.3 rad/s")
    info = ModelInfo.from_dict(
        {"model_id": rig.status().model_id, "sequence": SEQUENCE, "dof": 3,
         "joint_names": list(NAMES),
         "limits": [{"acceleration": value, "jerk": value}] * 3}
    )  # fmt: skip
    t_info = rig.put(keys.model_info(ROBOT), info)
    _, note = rig.wait_status(lambda s: "the whole message is refused" in s.reason, 5.0, t_info)
    assert f"acceleration limit {value:g}" in note.reason
    t_stop = rig.put(keys.bus_stop(ROBOT), Stop("limits"))
    t_idle, idle = rig.wait_status(lambda s: s.state == "idle", 5.0, t_stop)
    assert idle.reason.startswith("stopped") and t_idle - t_stop < 1.5
    _assert_smooth(_rpdo_node1_since(rig, t0))


def test_a_longer_model_during_a_motion_ends_it_with_the_smooth_stop(rig: Rig) -> None:
    """Issue 20 row 5: the bring-up's failure cleared the motion (0.76 rad/s to rest in 41 ms)."""
    trajectory, _ = _move(rig, -0.6 if _q(rig)[0] > 0 else 0.6, v_max=H_VELOCITY)
    t0 = rig.send(trajectory)
    rig.wait_status(lambda s: s.state == "executing", 10.0, t0)
    wait_for(lambda: np.abs(rig.joint_state()["velocity"]).max() > 0.3, 5.0, "0.3 rad/s")
    longer = SEQUENCE + "-L1"
    rig.put(keys.discovery_sequence(ROBOT), Sequence(longer, model_id(parse_sequence(longer)), ()))
    _, fault = rig.wait_status(lambda s: s.state == "fault", 10.0, t0)
    assert "failed" in fault.reason or "not the chain" in fault.reason, fault.reason
    wait_for(lambda: np.abs(rig.joint_state()["velocity"]).max() < 0.05, 5.0, "the arm at rest")
    _assert_smooth(_rpdo_node1_since(rig, t0))
    t_stop = rig.put(keys.bus_stop(ROBOT), Stop("clear"))
    wait_ready(rig, 20.0, t_stop)


def test_another_master_on_the_can_bus_faults_it_naming_the_can_id(rig: Rig) -> None:
    """Issue 20 row 6: RPDO1 + SYNC from someone else moved joint 1 at 5x its limit, unseen."""
    trajectory, _ = _move(rig, 0.3)
    t0 = rig.send(trajectory)
    rig.wait_status(lambda s: s.state == "executing", 10.0, t0)
    intruder = can.Bus(interface="virtual", channel=rig.channel)
    try:
        for cob_id, data in ((COB_RPDO1 + 1, b"\0\0\0\0"), (COB_SYNC, b"")):
            intruder.send(can.Message(arbitration_id=cob_id, data=data, is_extended_id=False))
        _, fault = rig.wait_status(lambda s: "another master" in s.reason, 5.0, t0)
    finally:
        intruder.shutdown()
    assert fault.state == "fault"
    assert "CAN id 0x201" in fault.reason or "CAN id 0x080" in fault.reason
    t_stop = rig.put(keys.bus_stop(ROBOT), Stop("it was a test"))
    wait_ready(rig, 20.0, t_stop)


def test_another_master_that_keeps_sending_is_held_by_quick_stop(rig: Rig) -> None:
    """Issue 20 row 6 again, as it was sent: the following-error window off (SDO 0x6065),
    then RPDO1 + SYNC every 2 ms for 0.8 s toward 0.6 rad away. The streamed stop lost to it:
    the drive obeyed the other master all the way. Now every drive is in quick stop, holding on
    its own, and bus/stop brings them back."""
    trajectory, _ = _move(rig, 0.3)
    t0 = rig.send(trajectory)
    rig.wait_status(lambda s: s.state == "executing", 10.0, t0)
    q0 = _q(rig)[0]
    target = round((q0 + 0.6) * POSITION_UNITS_PER_RAD).to_bytes(4, "little", signed=True)
    window_off = bytes([0x23, 0x65, 0x60, 0x00]) + (0xFFFFFFFF).to_bytes(4, "little")
    intruder = can.Bus(interface="virtual", channel=rig.channel)
    t_in = time.monotonic()
    try:
        intruder.send(can.Message(arbitration_id=0x601, data=window_off, is_extended_id=False))
        while time.monotonic() - t_in < 0.8:
            intruder.send(
                can.Message(arbitration_id=COB_RPDO1 + 1, data=target, is_extended_id=False)
            )
            intruder.send(can.Message(arbitration_id=COB_SYNC, data=b"", is_extended_id=False))
            time.sleep(0.002)  # the other master's own pace
    finally:
        intruder.shutdown()
    _, fault = rig.wait_status(lambda s: "kept sending" in s.reason, 5.0, t_in)
    assert fault.state == "fault" and "quick stop" in fault.reason
    # How far the joint went before the drives took the quick stop depends on this one
    # process's backlog of the other master's frames (bench_bus_safety.py --issue20 measures
    # it: 0.107 rad); that the drives hold on their own, at rest, does not.
    drives = [m.drive for m in rig.chain.modules]
    wait_for(lambda: all(d.state is State.QUICK_STOP_ACTIVE for d in drives), 5.0, "quick stop")
    wait_for(lambda: abs(rig.joint_state()["velocity"][0]) < 0.01, 5.0, "joint 1 at rest")
    t_stop = rig.put(keys.bus_stop(ROBOT), Stop("it was a test"))
    wait_ready(rig, 20.0, t_stop)  # the bring-up enables the drives out of quick stop
    trajectory, _ = _move(rig, 0.1)
    t_move = time.monotonic()
    assert command(rig.client, keys.bus_trajectory(ROBOT), trajectory, timeout_s=10.0).accepted
    rig.wait_status(lambda s: s.reason == "trajectory done", 10.0, t_move)


def test_trajectories_come_to_the_gateway_and_the_stop_to_the_bus(rig: Rig) -> None:
    """A flood's bytes go to the bus's child process, on a Zenoh link of its own (gateway.py):
    the stop, the CAN frames and the statuses never wait behind them, nor for the GIL."""
    main_zid = str(rig.service.service.session.zid())
    repliers, errors = {}, {}
    for key in (keys.bus_trajectory(ROBOT), keys.bus_stop(ROBOT)):
        # a malformed payload: answered with an error (and, for the stop, stopped anyway)
        replies = list(rig.client.get(key, payload=b"{", timeout=5.0))
        assert len(replies) == 1, (key, replies)
        assert replies[0].err is not None, key
        repliers[key] = str(replies[0].replier_id.zid)
        errors[key] = replies[0].err.payload.to_string()
    assert repliers[keys.bus_stop(ROBOT)] == main_zid
    assert repliers[keys.bus_trajectory(ROBOT)] != main_zid
    # the child's answer is the bus's: the decoder's error, which names what is wrong
    assert "bad_request" in errors[keys.bus_trajectory(ROBOT)]
    assert "JSON" in errors[keys.bus_trajectory(ROBOT)], errors
    wait_ready(rig, 10.0)


def test_only_a_client_has_a_gateway(zenoh_router) -> None:
    endpoint = zenoh_router.endpoint
    client = argparse.Namespace(mode="client", connect=[endpoint], listen=None, config=None)
    assert gateway_args(client) == ["--mode", "client", "--connect", endpoint]
    # a peer that listens would listen twice; a peer reaches its peers on its own links only
    listen = [f"tcp/127.0.0.1:{free_tcp_port()}"]
    peer = argparse.Namespace(mode="peer", connect=None, listen=listen, config=None)
    assert gateway_args(peer) is None


def test_a_gateway_that_dies_is_started_again_and_the_bus_says_so(rig: Rig) -> None:
    gateway = rig.service.gateway
    assert gateway is not None and gateway.ready.is_set()
    old = gateway._process
    assert old is not None
    old.kill()
    wait_for(lambda: gateway._process is not old and gateway.ready.is_set(), 30.0, "a new one")
    # and it serves: a malformed query is answered by the new child
    replies = list(rig.client.get(keys.bus_trajectory(ROBOT), payload=b"[]", timeout=5.0))
    assert len(replies) == 1 and replies[0].err is not None
    status = request(
        rig.client, keys.service_status(ROBOT, "actuator_bus"), ServiceStatus, timeout_s=5.0
    )
    wait_for(
        lambda: (
            request(
                rig.client, keys.service_status(ROBOT, "actuator_bus"), ServiceStatus, timeout_s=5.0
            ).state
            == "ready"
        ),
        10.0,
        "ready again",
    )
    assert status.state in ("ready", "loading")


def test_a_flood_of_large_trajectories_does_not_delay_the_stop(rig: Rig) -> None:
    """Issue 20 row 4: 18 x 15 MB (wrong model) then bus/stop: the first answer came 5.27 s
    later and a probe trajectory queued before the stop still ran 20 s later."""
    q0 = _q(rig)
    point = {"q": [0.123456789012345] * 3, "v": [0.0] * 3, "a": [0.0] * 3}
    big = json.dumps(
        {"model_id": "mod3-000000000000", "joint_names": list(NAMES),
         "points": [{"t": i * 0.01, **point} for i in range(45_000)]}
    ).encode()  # fmt: skip
    probe, _ = _move(rig, 0.3)
    t0 = time.monotonic()
    for _ in range(6):
        rig.client.put(keys.bus_trajectory(ROBOT), big)
    rig.send(probe)
    t_stop = rig.put(keys.bus_stop(ROBOT), Stop("flood"))
    t_answer, _ = rig.wait_status(lambda s: "stop requested: flood" in s.reason, 5.0, t_stop)
    latency_s = t_answer - t_stop
    time.sleep(3.0)
    with rig.lock:
        executing = [s for t, s in rig.statuses if t > t0 and s.state == "executing"]
        stamps = [t for t, _ in rig.states if t > t0]
    assert not executing, executing  # the probe was cancelled, the flood refused
    # held: a started probe goes 0.3 rad; a twin starved by the flood's decoding sags a few
    # mrad under gravity and is pulled back (5.3 mrad once in CI)
    assert np.abs(rig.positions_since(t0) - q0).max() < 0.02
    assert max(np.diff(stamps)) < 1.0  # joint states kept flowing
    assert latency_s < 1.0, latency_s  # bench/bench_bus_safety.py measures it


def test_after_a_burst_of_plugs_and_unplugs_the_bus_is_ready_on_the_chain_by_itself(
    rig: Rig,
) -> None:
    """Issue 21 row 4 (and item 2): plug L1, unplug it 0.2 s later, during a motion: the bus
    faulted mid-motion on the superseded bring-up and stayed in fault. Now the newer model
    cancels the older bring-up, the motion (if any) stops smoothly, and the bus is ready on
    the current chain without bus/stop. The bound here is a test's; bench_bus_issue20.py
    measures it (the goal is 2 s of the last event, discovery's share included)."""
    current = rig.status().model_id
    trajectory, _ = _move(rig, -0.4 if _q(rig)[0] > 0 else 0.4)
    t0 = rig.send(trajectory)
    rig.wait_status(lambda s: s.state == "executing", 10.0, t0)
    rig.chain.plug("L1")
    time.sleep(0.2)
    rig.chain.unplug(4)
    t_last = time.monotonic()
    t_ready, _ = rig.wait_status(
        lambda s: (
            s.state == "idle"
            and s.model_id == current
            and not s.reason.startswith(("bringing", "refused"))
        ),
        10.0,
        t_last,
    )
    print(f"ready on the current chain {t_ready - t_last:.2f} s after the last event")
    assert rig.service.bus.model.model_id == current
    assert not rig.service.bus.model_change_pending
    with rig.lock:
        faults = [s for t, s in rig.statuses if t > t0 and s.state == "fault"]
    assert not faults, faults
    _assert_smooth(_rpdo_node1_since(rig, t0))
    # and it takes a trajectory again
    again, _ = _move(rig, 0.1)
    assert command(rig.client, keys.bus_trajectory(ROBOT), again, timeout_s=10.0).accepted
