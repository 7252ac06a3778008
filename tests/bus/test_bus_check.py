"""The actuator bus's trajectory check and hardware limits (issue 11), without a bus.

Each row of issue 11's table that a check must refuse is one case here (the same rows run end
to end on the simulated arm in tests/bus/test_bus_safety.py); a hypothesis sweep over random
trajectories checks that whatever is accepted streams setpoints within the limits.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import assume, given
from hypothesis import strategies as st

from common.canbus.objects import (
    PRODUCT_CODES,
    REVISION_NUMBER,
    VENDOR_ID,
    ModuleDescriptor,
    ModuleIdentity,
)
from common.fabric.messages import ModelInfo, Trajectory, TrajectoryPoint
from common.model.catalogue import default_catalogue
from common.model.sequence import parse_sequence
from services.actuator_bus.check import (
    MAX_DURATION_S,
    MAX_POINTS,
    SLACK,
    TrajectoryRefused,
    check_trajectory,
)
from services.actuator_bus.limits import (
    BusModel,
    ChainMismatch,
    DetectedDrive,
    bus_model,
    hardware_limits,
    verified_model,
)
from services.actuator_bus.motion import Hold, PathMotion
from tests.bus_rig import ruckig_trajectory

SEQUENCE = "H1-L3(pivot=90)-L3"
PERIOD_S = 0.01
NAMES = ("joint_1", "joint_2", "joint_3")
H = hardware_limits(default_catalogue().actuators["H"])
L = hardware_limits(default_catalogue().actuators["L"])


def _model(sequence: str = SEQUENCE) -> BusModel:
    return bus_model("mod3-test", sequence)


def _traj(*points: tuple[float, list[float], list[float], list[float]]) -> Trajectory:
    return Trajectory(
        "mod3-test",
        NAMES,
        tuple(TrajectoryPoint(t, tuple(q), tuple(v), tuple(a)) for t, q, v, a in points),
    )


def _refusal(trajectory: Trajectory, q_measured=(0.0, 0.0, 0.0), model=None) -> TrajectoryRefused:
    with pytest.raises(TrajectoryRefused) as info:
        check_trajectory(model or _model(), trajectory, q_measured, PERIOD_S)
    return info.value


Z = [0.0, 0.0, 0.0]


def test_hardware_limits_follow_the_catalogue() -> None:
    assert H.velocity_rad_s == pytest.approx(1.2776, abs=1e-4)  # issue 11's "1.28 rad/s"
    assert H.acceleration_rad_s2 == pytest.approx(2 * H.velocity_rad_s)  # "limit 2.56"
    assert H.jerk_rad_s3 == pytest.approx(H.acceleration_rad_s2 / 0.05)
    assert H.upper_rad == pytest.approx(np.radians(170)) and H.lower_rad == -H.upper_rad
    assert L.velocity_rad_s > H.velocity_rad_s and L.effort_nm == 6.8


# -- the rows of issue 11's table ----------------------------------------------------------
def test_row_zero_duration_is_refused() -> None:
    r = _refusal(_traj((0, Z, Z, Z), (0, [0.5, 0, 0], Z, Z)))
    assert "strictly increase" in str(r) and r.detail["point"] == 1


def test_row_one_radian_in_ten_ms_is_refused_naming_the_velocity() -> None:
    r = _refusal(_traj((0, Z, Z, Z), (0.01, [1.0, 0, 0], Z, Z)))
    assert r.detail["joint"] == "joint_1" and r.detail["quantity"] == "velocity"
    assert r.detail["limit"] == pytest.approx(H.velocity_rad_s)
    assert abs(r.detail["value"]) > H.velocity_rad_s
    assert "joint_1 velocity" in str(r) and "over its limit 1.2776 rad/s" in str(r)


def test_row_acceleration_40_at_a_point_is_refused() -> None:
    r = _refusal(_traj((0, Z, Z, Z), (2, [0.25, 0, 0], Z, [40, 0, 0]), (4, [0.5, 0, 0], Z, Z)))
    assert r.detail == {**r.detail, "point": 1, "joint": "joint_1", "quantity": "acceleration"}
    assert r.detail["value"] == 40 and r.detail["limit"] == pytest.approx(H.acceleration_rad_s2)


def test_row_points_at_rest_with_acceleration_8_are_refused() -> None:
    r = _refusal(_traj((0, Z, Z, Z), (1, Z, Z, [8, 0, 0]), (2, Z, Z, Z)))
    assert r.detail["quantity"] == "acceleration" and r.detail["value"] == 8


def test_row_last_point_moving_is_refused() -> None:
    r = _refusal(_traj((0, Z, Z, Z), (2, [1.0, 0, 0], [1.2, 0, 0], Z)))
    assert "must end at rest" in str(r) and r.detail["point"] == 1


def test_row_infinite_time_is_refused_even_past_the_message_layer() -> None:
    # from_json rejects 1e400; a Trajectory built in code is still checked by the bus
    r = _refusal(_traj((0, Z, Z, Z), (float("inf"), [0.1, 0, 0], Z, Z)))
    assert "not finite" in str(r)
    r = _refusal(_traj((0, Z, Z, Z), (1.0, [float("nan"), 0, 0], Z, Z)))
    assert "q=nan is not finite" in str(r) and r.detail["joint"] == "joint_1"


def test_row_45000_points_are_checked() -> None:
    trajectory, _ = ruckig_trajectory("mod3-test", Z, [1.0, -1.0, 1.5], v_max=0.0033, dt=0.01)
    assert 45_000 < len(trajectory.points) < MAX_POINTS
    points = list(trajectory.points)
    p = points[30_000]
    points[30_000] = TrajectoryPoint(p.t, (p.q[0] + 0.01, *p.q[1:]), p.v, p.a)  # a 1 cm kink
    r = _refusal(Trajectory("mod3-test", NAMES, tuple(points)))
    assert r.detail["point"] in (29_999, 30_000) and r.detail["joint"] == "joint_1"
    path = check_trajectory(_model(), trajectory, Z, PERIOD_S)  # unkinked: within the limits
    assert len(path.q) > 45_000


def test_row_stranger_widening_the_limits_does_not_widen_them() -> None:
    wide = [{"lower": -6.0, "upper": 6.0, "velocity": 20.0, "acceleration": 100, "jerk": 1e4}] * 3
    info = ModelInfo.from_dict(
        {"model_id": "mod3-test", "sequence": SEQUENCE, "dof": 3, "joint_names": list(NAMES),
         "limits": wide}
    )  # fmt: skip
    model = bus_model("mod3-test", SEQUENCE, info)
    assert model.limits[0] == H and model.limits[1] == L
    trajectory, _ = ruckig_trajectory("mod3-test", Z, [1.0, 0, 0], v_max=4.0, a_max=20, j_max=400)
    assert trajectory.points[-1].t < 0.8
    r = _refusal(trajectory, model=model)
    assert r.detail["quantity"] in ("velocity", "acceleration") and r.detail["joint"] == "joint_1"


def test_narrower_limits_from_model_info_are_kept() -> None:
    narrow = [{"lower": -1.0, "upper": 1.0, "velocity": 0.5}] * 3
    info = ModelInfo.from_dict(
        {"model_id": "mod3-test", "sequence": SEQUENCE, "dof": 3, "joint_names": list(NAMES),
         "limits": narrow}
    )  # fmt: skip
    model = bus_model("mod3-test", SEQUENCE, info)
    assert model.limits[0].upper_rad == 1.0 and model.limits[0].velocity_rad_s == 0.5
    assert model.limits[0].acceleration_rad_s2 == H.acceleration_rad_s2


# -- the other checks ------------------------------------------------------------------------
def test_a_path_between_points_beyond_the_limit_is_refused() -> None:
    """Every point inside 170°, but moving at the middle one: the path between overshoots."""
    trajectory = _traj(
        (0, [2.9, 0, 0], Z, Z), (1.0, [2.95, 0, 0], [0.3, 0, 0], Z), (2.0, [2.9, 0, 0], Z, Z)
    )
    assert all(p.q[0] < H.upper_rad for p in trajectory.points)
    r = _refusal(trajectory, [2.9, 0, 0])
    assert r.detail["quantity"] == "position" and r.detail["point"] == 1
    assert 1.0 < r.detail["t_s"] < 2.0 and r.detail["value"] > H.upper_rad
    assert "over its upper limit 2.9671 rad" in str(r)


def test_the_start_must_be_near_the_measured_position() -> None:
    trajectory, _ = ruckig_trajectory("mod3-test", [0.3, 0, 0], Z)
    r = _refusal(trajectory, Z)
    assert r.detail["quantity"] == "start offset" and r.detail["value"] == pytest.approx(0.3)
    check_trajectory(_model(), trajectory, [0.28, 0, 0], PERIOD_S)  # within 0.05 rad


def test_caps_on_points_and_duration() -> None:
    points = tuple(TrajectoryPoint(k * 0.01, tuple(Z), tuple(Z), tuple(Z)) for k in range(2))
    long = Trajectory(
        "mod3-test", NAMES, (points[0], TrajectoryPoint(MAX_DURATION_S + 1, *[tuple(Z)] * 3))
    )
    assert _refusal(long).detail["quantity"] == "duration"
    many = Trajectory(
        "mod3-test",
        NAMES,
        tuple(
            TrajectoryPoint(k * 1e-3, tuple(Z), tuple(Z), tuple(Z)) for k in range(MAX_POINTS + 1)
        ),
    )
    assert f"over the cap of {MAX_POINTS}" in str(_refusal(many))
    assert "at least 2" in str(_refusal(Trajectory("mod3-test", NAMES, points[:1])))


def test_stale_model_and_wrong_joints_are_refused() -> None:
    trajectory, _ = ruckig_trajectory("mod3-test", Z, [0.1, 0, 0])
    stale = Trajectory("mod3-other", NAMES, trajectory.points)
    assert "re-plan" in str(_refusal(stale))
    wrong = Trajectory("mod3-test", ("a", "b", "c"), trajectory.points)
    assert "are not the model's" in str(_refusal(wrong))


# -- the chain on the bus ----------------------------------------------------------------------
def _drives(sequence: str) -> list[DetectedDrive]:
    out = []
    for i, unit in enumerate(parse_sequence(sequence).units):
        identity = ModuleIdentity(VENDOR_ID, PRODUCT_CODES[unit.kind], REVISION_NUMBER, i)
        descriptor = ModuleDescriptor.from_unit(unit.kind, unit.k, unit.pivot_deg, unit.port_deg)
        out.append(DetectedDrive(i + 1, identity, descriptor))
    return out


def test_a_model_is_verified_against_the_chain() -> None:
    model = verified_model(_model(), _drives(SEQUENCE), None)
    assert model.verified and model.limits == (H, L, L)


@pytest.mark.parametrize(
    ("on_bus", "extra", "expected"),
    [
        ("H1-L3-L3", None, "node 2 is L3, the model says L3(pivot=90)"),
        ("H1-H3(pivot=90)-L3", None, "node 2 is H3(pivot=90), the model says L3(pivot=90)"),
        (SEQUENCE, 4, "node 4 answers too, the model has only 3 modules"),
    ],
)
def test_a_model_that_is_not_the_chain_is_refused(on_bus: str, extra, expected: str) -> None:
    with pytest.raises(ChainMismatch, match="is not the chain on the bus") as info:
        verified_model(_model(), _drives(on_bus), extra)
    assert expected in str(info.value)


def test_an_unknown_product_code_is_refused() -> None:
    drives = _drives(SEQUENCE)
    bad = dataclasses.replace(drives[0].identity, product_code=0x12345678)
    drives[0] = dataclasses.replace(drives[0], identity=bad)
    with pytest.raises(ChainMismatch, match="0x12345678 is no actuator"):
        verified_model(_model(), drives, None)


# -- what is streamed --------------------------------------------------------------------------
def _stream(path, q_hold) -> np.ndarray:
    """The setpoints the timing loop sends: the hold, then cycle k = 1, 2, ... of PathMotion."""
    motion = PathMotion(path)
    out = [Hold(q_hold).sample(0.0)[0]]
    k = 1
    while True:
        t = k * PERIOD_S
        out.append(motion.sample(t)[0])
        if motion.done(t):
            break
        k += 1
    out += [out[-1]] * 2
    return np.array(out)


@st.composite
def trajectories(draw) -> Trajectory:
    """Random trajectories: waypoints, times and velocities/accelerations up to 1.5x the
    limits; about half of them are smooth enough to pass."""
    m = draw(st.integers(2, 6))
    scale = draw(st.sampled_from([0.0, 0.2, 0.6, 1.0, 1.5]))
    vmax = np.array([H.velocity_rad_s, L.velocity_rad_s, L.velocity_rad_s])
    amax = 2 * vmax
    q = [np.zeros(3)]
    t = [0.0]
    for _ in range(m - 1):
        step = np.array(draw(st.lists(st.floats(-0.5, 0.5), min_size=3, max_size=3)))
        q.append(np.clip(q[-1] + step, -2.9, 2.9))
        t.append(t[-1] + draw(st.floats(0.05, 3.0)))
    points = []
    for k in range(m):
        inner = 0 < k < m - 1
        frac = np.array(draw(st.lists(st.floats(-1, 1), min_size=6, max_size=6)))
        v = frac[:3] * vmax * scale if inner else np.zeros(3)
        a = frac[3:] * amax * scale if inner else np.zeros(3)
        points.append(TrajectoryPoint(t[k], tuple(q[k]), tuple(v), tuple(a)))
    return Trajectory("mod3-test", NAMES, tuple(points))


@given(trajectories())
def test_accepted_trajectories_stream_within_the_limits(trajectory: Trajectory) -> None:
    model = _model()
    try:
        path = check_trajectory(model, trajectory, Z, PERIOD_S)
    except TrajectoryRefused as exc:
        assert str(exc) and exc.detail.get("joint") in NAMES  # one joint, one number
        return
    stream = _stream(path, np.zeros(3))
    vmax = np.array([x.velocity_rad_s for x in model.limits])
    amax = np.array([x.acceleration_rad_s2 for x in model.limits])
    velocity = np.diff(stream, axis=0) / PERIOD_S
    assert np.all(np.abs(velocity) <= vmax * (1 + SLACK["velocity"]) + 1e-9)
    assert np.all(
        np.abs(np.diff(velocity, axis=0)) / PERIOD_S <= amax * (1 + SLACK["acceleration"]) + 1e-9
    )
    assert np.all(np.abs(stream) <= np.radians(170) + 1e-6)
    np.testing.assert_allclose(stream[-1], trajectory.points[-1].q)


@given(
    st.lists(st.floats(-2.5, 2.5), min_size=3, max_size=3),
    st.floats(0.1, 1.0),
)
def test_trajectories_within_the_limits_are_accepted(goal: list[float], v_frac: float) -> None:
    """The other side: a jerk-limited rest-to-rest motion under the limits always passes."""
    assume(max(abs(x) for x in goal) > 0.01)
    trajectory, path = ruckig_trajectory(
        "mod3-test", Z, goal, v_max=v_frac * H.velocity_rad_s, a_max=2.0, j_max=40.0, dt=0.01
    )
    streamed = check_trajectory(_model(), trajectory, Z, PERIOD_S)
    assert streamed.duration_s == pytest.approx(path.duration, abs=PERIOD_S)
