"""Issue 20 items 1-2 without a router: limits from the wire only narrow, within the floor; the
stop never depends on them; the latch; another master's frames (tests/bus_offline.py drives
the real executor's cycle by hand)."""

from __future__ import annotations

import dataclasses
import math
import struct

import numpy as np
import pytest

from common.canbus.cia402 import Controlword
from common.canbus.objects import COB_RPDO2
from common.fabric.messages import ModelInfo
from common.model.catalogue import default_catalogue
from services.actuator_bus.check import TrajectoryArrays
from services.actuator_bus.decoder import INLINE_BYTES, DecoderProcess
from services.actuator_bus.intruder import master_frame
from services.actuator_bus.limits import LIMIT_FLOOR, LimitsRefused, bus_model, hardware_limits
from services.actuator_bus.motion import BrakeMotion, Hold, StopMotion, safe_stop
from tests.bus_offline import OfflineBus, stream_excess, two_point

SEQUENCE = "H1-L3(pivot=90)-L3"
NAMES = ("joint_1", "joint_2", "joint_3")
H = hardware_limits(default_catalogue().actuators["H"])


def _info(**limit: float) -> ModelInfo:
    # built in code, so NaN gets through (JSON has none): the bus must refuse it itself
    return ModelInfo(
        model_id="mod3-x", sequence=SEQUENCE, dof=3, joint_names=NAMES, limits=(limit, {}, {})
    )


@pytest.mark.parametrize("key", ["velocity", "acceleration", "jerk", "effort"])
@pytest.mark.parametrize("value", [0.0, 1e-9, math.nan, -1.0, math.inf])
def test_a_limit_that_is_zero_tiny_nan_or_negative_refuses_the_whole_message(
    key: str, value: float
) -> None:
    with pytest.raises(LimitsRefused, match=f"joint_1 {key} limit") as err:
        bus_model("mod3-x", SEQUENCE, _info(**{key: value}))
    assert "mod3-x" in str(err.value)


def test_a_narrowing_within_the_floor_is_taken_and_a_widening_is_not() -> None:
    floor = LIMIT_FLOOR * H.acceleration_rad_s2
    model = bus_model("mod3-x", SEQUENCE, _info(acceleration=floor * 1.01, velocity=99.0))
    assert model.limits[0].acceleration_rad_s2 == pytest.approx(floor * 1.01)
    assert model.limits[0].velocity_rad_s == H.velocity_rad_s  # wider: the hardware's
    assert model.hardware[0] == H  # what the stop uses: never narrowed
    with pytest.raises(LimitsRefused, match="under the floor"):
        bus_model("mod3-x", SEQUENCE, _info(acceleration=floor * 0.99))
    with pytest.raises(LimitsRefused, match="position limits"):
        bus_model("mod3-x", SEQUENCE, _info(lower=0.5, upper=0.5))
    with pytest.raises(LimitsRefused, match="not a finite number"):
        bus_model("mod3-x", SEQUENCE, _info(jerk="fast"))  # type: ignore[arg-type]


def test_the_stop_plans_with_the_hardware_and_falls_back_to_a_brake_then_quick_stop() -> None:
    q, v, a = np.zeros(3), np.array([1.2, -0.8, 0.5]), np.zeros(3)
    hw = bus_model("mod3-x", SEQUENCE).hardware
    stop = safe_stop(q, v, a, hw)
    assert isinstance(stop, StopMotion) and stop.duration_s < 1.0
    assert np.abs(stop.sample(stop.duration_s)[1]).max() < 1e-9  # at rest
    broken = tuple(dataclasses.replace(lim, acceleration_rad_s2=0.0) for lim in hw)
    brake = safe_stop(q, v, a, broken)
    assert isinstance(brake, BrakeMotion)
    assert brake.duration_s == pytest.approx(1.2 / 2.0)
    assert np.abs(brake.sample(10.0)[1]).max() == 0.0
    assert safe_stop(np.full(3, math.nan), v, a, hw) is None  # then the bus quick-stops


@pytest.mark.parametrize("value", [0.0, 1e-9, math.nan, -1.0])
def test_stop_during_a_motion_after_model_info_with_limits_at(value: float) -> None:
    """Issue 20 row 1 at the unit level: the model/info is refused whole (the service says so
    and does not pass it on); even a model whose limits were narrowed to the floor stops in
    the hardware's time."""
    with pytest.raises(LimitsRefused):
        bus_model("mod-offline", SEQUENCE, _info(acceleration=value, jerk=value))
    off = OfflineBus.make()
    try:
        model = off.bus.model
        q0 = off.bus._motion.q
        assert off.send(two_point(model.model_id, NAMES, q0, q0 + np.array([0.6, 0, 0]), 1.5))
        off.cycle(60)  # moving now
        at_floor = tuple(
            {
                "acceleration": hw.acceleration_rad_s2 * LIMIT_FLOOR * 1.01,
                "jerk": hw.jerk_rad_s3 * LIMIT_FLOOR * 1.01,
            }
            for hw in model.hardware
        )
        narrowed = bus_model(
            model.model_id,
            SEQUENCE,
            ModelInfo(
                model_id=model.model_id, sequence=SEQUENCE, dof=3, joint_names=NAMES,
                limits=at_floor,
            ),
        )  # fmt: skip
        off.bus.on_model(narrowed)  # the floor itself: taken, but only between motions
        assert off.bus.model.limits[0].acceleration_rad_s2 == H.acceleration_rad_s2
        rest_s = off.bus.stop("test")
        assert 0 < rest_s < 1.0, rest_s
        off.run_until_idle(5.0)
        assert off.bus.state == "idle" and off.bus.reason.startswith("stopped")
        excess = stream_excess(off.targets, model.hardware)
        assert max(excess.values()) <= 1.0, excess
        # once at rest, the narrowing holds
        assert off.bus.model.limits[0].acceleration_rad_s2 < H.acceleration_rad_s2
    finally:
        off.close()


def test_the_latch_cancels_what_came_before_the_stop_and_only_that() -> None:
    off = OfflineBus.make()
    try:
        bus = off.bus
        q0 = bus._motion.q
        trajectory = two_point(bus.model.model_id, NAMES, q0, q0 + np.array([0.1, 0, 0]), 0.5)
        before = bus.next_seq()  # arrived, still being decoded
        bus.stop("latch")  # while idle: latched
        assert not off.send_seq(trajectory, before)
        assert "cancelled by a bus/stop" in bus.reason
        assert isinstance(bus._motion, Hold)
        assert off.send(trajectory)  # sent after the stop: runs
        assert bus.state == "executing"
    finally:
        off.close()


def test_a_model_change_pending_refuses_trajectories_and_the_current_one_cancels_it() -> None:
    off = OfflineBus.make()
    try:
        bus = off.bus
        q0 = bus._motion.q
        longer = bus_model("mod4-other", SEQUENCE + "-L1")
        bus.on_model(longer)
        assert bus.model_change_pending
        assert not off.send(two_point(bus.model.model_id, NAMES, q0, q0, 0.5))
        assert "is coming up" in bus.reason
        bus.on_model(bus_model(bus.model.model_id, SEQUENCE))  # the chain as it was
        assert not bus.model_change_pending
        assert off.send(two_point(bus.model.model_id, NAMES, q0, q0 + np.array([0.05, 0, 0]), 0.5))
    finally:
        off.close()


def test_another_masters_frames_are_told_from_everyone_elses() -> None:
    assert master_frame(0x080, b"") == "SYNC"
    assert master_frame(0x201, b"\0\0\0\0") == "RPDO1 to node 1"
    assert master_frame(0x000, b"\x02\x03") == "NMT command 0x02 to node 3"
    assert master_frame(0x603, b"\x2f\x65\x60\x00\0\0\0\0") == "SDO download to node 3"
    assert master_frame(0x603, b"\x40\x18\x10\x01\0\0\0\0") is None  # an upload: discovery
    for anyone in (0x081, 0x181, 0x281, 0x583, 0x701, 0x7E4, 0x7E5):  # EMCY, TPDOs, SDO tx...
        assert master_frame(anyone, b"\0" * 8) is None


def test_an_alarm_stops_smoothly_and_faults_naming_the_frame() -> None:
    off = OfflineBus.make()
    try:
        bus = off.bus
        q0 = bus._motion.q
        assert off.send(two_point(bus.model.model_id, NAMES, q0, q0 + np.array([0.5, 0, 0]), 1.3))
        off.cycle(40)
        bus.alarm("another master on the CAN bus: SYNC (CAN id 0x080) that this bus did not send")
        off.cycle()
        assert bus.state == "fault" and "0x080" in bus.reason
        assert isinstance(bus._motion, StopMotion)
        off.cycle(100)
        assert max(stream_excess(off.targets, bus.model.hardware).values()) <= 1.0
    finally:
        off.close()


def test_another_master_that_keeps_sending_gets_quick_stop_a_burst_does_not() -> None:
    """A CSP drive obeys the latest RPDO1 from anyone: against a master that goes on sending,
    the streamed stop loses, so the drives get quick stop; a burst's tail does not escalate."""
    off = OfflineBus.make()
    sent: list[tuple[int, bytes]] = []
    try:
        bus = off.bus
        bus.drives.network.send_message = lambda cob, data: sent.append((cob, bytes(data)))  # type: ignore[method-assign]
        q0 = bus._motion.q
        assert off.send(two_point(bus.model.model_id, NAMES, q0, q0 + np.array([0.5, 0, 0]), 1.3))
        off.cycle(40)
        for _ in range(2):  # the alarm's frame and the next one of its burst
            bus.foreign_frame()
        bus.alarm(
            "another master on the CAN bus: RPDO1 to node 1 (CAN id 0x201) that this bus did not send"
        )
        off.cycle()
        bus.foreign_frame()  # one straggler: still the smooth stop
        off.cycle(5)
        assert isinstance(bus._motion, StopMotion) and "quick stop" not in bus.reason
        assert not [c for c, _ in sent if c - COB_RPDO2 in (1, 2, 3)]
        for _ in range(5):  # 2 ms apart: a whole cycle's worth
            bus.foreign_frame()
        off.cycle()
        assert bus.state == "fault" and "kept sending" in bus.reason and "0x201" in bus.reason
        assert bus._motion is None and bus._pending is None  # no more targets from us
        quick = struct.pack("<H", int(Controlword.QUICK_STOP))
        assert sorted(c for c, d in sent if d == quick) == [COB_RPDO2 + n for n in (1, 2, 3)]
        n_targets = len(off.targets)
        for _ in range(10):
            bus.foreign_frame()
        off.cycle(5)
        assert len(off.targets) == n_targets  # held by the drives, and said once
        assert bus.reason.count("kept sending") == 1
    finally:
        off.close()


def test_the_decoder_process_gives_the_arrays_the_check_takes() -> None:
    from tests.bus_rig import ruckig_trajectory

    trajectory, _ = ruckig_trajectory("mod3-x", [0.0] * 3, [0.5, -0.2, 0.3], dt=0.001)
    payload = trajectory.to_json()
    assert len(payload) > INLINE_BYTES  # through the child
    decoder = DecoderProcess().start()
    try:
        arrays = decoder.decode(payload)
        assert isinstance(arrays, TrajectoryArrays) and arrays.joint_names == NAMES
        assert arrays.q.shape == (len(trajectory.points), 3)
        assert arrays.q[-1].tolist() == list(trajectory.points[-1].q)
        with pytest.raises(Exception, match="model_id"):
            decoder.decode(b"{" + b" " * INLINE_BYTES + b"}")
    finally:
        decoder.close()
