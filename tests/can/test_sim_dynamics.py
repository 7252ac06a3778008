"""The simulator's arm dynamics: servo gains, tracking, and the sag of an arm too heavy for it."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest
import ruckig

from common.model.catalogue import default_catalogue
from common.model.robot import build_robot
from common.model.sequence import parse_sequence
from simulator.dynamics import (
    REFERENCE_ERROR_RAD,
    ArmState,
    arm_model,
    closed_loop,
    servo_for,
    step,
    with_payload,
)

DEFAULT_ARM = "H1-L3(pivot=90)-L3"
LONG_ARM = "H1-L3(pivot=90)-L3-L3"  # joint 2 is an L carrying two links


def _arm(text: str):
    return arm_model(build_robot(parse_sequence(text), geometry=False))


@pytest.mark.parametrize("kind", ["H", "L"])
def test_paper_gains_scale_by_peak_torque_per_reference_error(kind: str) -> None:
    act = default_catalogue().actuators[kind]
    servo = servo_for(act)
    p, _, d = act.pid
    # P = 2 normalised units: peak torque at 1/P of the reference error.
    assert servo.saturation_error_rad == pytest.approx(REFERENCE_ERROR_RAD / p)
    assert servo.kd_nm_s_rad / servo.kp_nm_rad == pytest.approx(d / p)
    with pytest.raises(ValueError, match="reference_error_rad"):
        servo_for(act, reference_error_rad=0.0)


@pytest.mark.parametrize("sequence", [DEFAULT_ARM, "H1-H4-L4", "H1-H3(pivot=90)-H3-L3-L3-L1"])
def test_servo_is_stable_and_well_damped_at_1khz(sequence: str) -> None:
    arm = _arm(sequence)
    for omega, zeta in closed_loop(arm):
        assert omega * 1e-3 < 0.5  # far inside semi-implicit Euler's stability bound of 2
        assert 0.3 < zeta < 2.0
    # And numerically: a 0.3 rad step settles without ringing up.
    state = ArmState.at_rest(arm)
    target = np.full(arm.nq, 0.3)
    for _ in range(1500):
        step(arm, state, target, np.zeros(arm.nq))
    assert np.all(np.abs(state.v) < 1e-3)
    g = pin.computeGeneralizedGravity(arm.model, arm.model.createData(), state.q)
    # What is left is the static sag, gravity over the servo stiffness (no integral term).
    np.testing.assert_allclose(target - state.q, g / arm.kp, atol=2e-3)


def _ruckig_path(q0, q1, v_max, duration_hint=None):
    n = len(q0)
    inp = ruckig.InputParameter(n)
    inp.current_position, inp.target_position = list(q0), list(q1)
    inp.max_velocity, inp.max_acceleration, inp.max_jerk = list(v_max), [4.0] * n, [40.0] * n
    traj = ruckig.Trajectory(n)
    ruckig.Ruckig(n).calculate(inp, traj)
    return traj


def test_default_arm_tracks_a_fast_motion_closely() -> None:
    arm = _arm(DEFAULT_ARM)
    v_max = [s.velocity_limit_rad_s for s in arm.servos]
    path = _ruckig_path([0.0, 0.0, 0.0], [1.2, -1.0, 1.4], v_max)
    state = ArmState.at_rest(arm)
    worst = 0.0
    for k in range(int(path.duration / 1e-3) + 500):
        q_ref, v_ref, _ = path.at_time(min(k * 1e-3, path.duration))
        step(arm, state, np.array(q_ref), np.array(v_ref))
        worst = max(worst, float(np.max(np.abs(np.array(q_ref) - state.q))))
    assert worst < 0.02  # docs/actuator-bus.md: tracking bound of the simulated servo
    np.testing.assert_allclose(state.q, [1.2, -1.0, 1.4], atol=0.01)
    assert np.all(np.abs(state.tau) < arm.tau_peak)


def test_an_arm_too_heavy_sags_and_saturates() -> None:
    """The same pose: held with no payload, lost with 1 kg, where gravity needs > 6.8 N m."""
    outstretched = np.array([0.0, np.pi / 2, 0.0, 0.0])
    light = _arm(LONG_ARM)
    heavy = with_payload(light, 1.0)
    data = heavy.model.createData()
    assert abs(pin.computeGeneralizedGravity(heavy.model, data, outstretched)[1]) > 6.8
    errors = {}
    for name, arm in (("light", light), ("heavy", heavy)):
        state = ArmState.at_rest(arm, outstretched)
        last_second = []
        for k in range(3000):
            step(arm, state, outstretched, np.zeros(arm.nq))
            if k >= 2000:
                last_second.append(abs(outstretched[1] - state.q[1]))
        errors[name] = float(np.mean(last_second))
        if name == "heavy":
            assert abs(state.tau[1]) == pytest.approx(arm.tau_peak[1])  # saturated
    assert errors["light"] < 0.05
    assert errors["heavy"] > 0.5  # visibly sagged: it fell until gravity dropped below peak


def test_hard_stops_hold_the_joint_at_its_limit() -> None:
    arm = _arm(DEFAULT_ARM)
    state = ArmState.at_rest(arm)
    beyond = np.array([4.0, 0.0, 0.0])  # 229°, past the 170° travel
    for _ in range(3000):
        step(arm, state, beyond, np.zeros(arm.nq))
    assert state.q[0] == pytest.approx(arm.q_limit[0])
    with pytest.raises(ValueError, match="shape"):
        ArmState.at_rest(arm, [0.0])


class _Clock:
    """``time`` for simulator.twin, moved by the test: the wall clock of a starved process."""

    UNIX_NS = 1_765_000_000 * 10**9

    def __init__(self) -> None:
        self.ns = 10**9

    def perf_counter_ns(self) -> int:
        return self.ns

    def time_ns(self) -> int:
        return self.ns + self.UNIX_NS

    def unix_s(self, ns: int) -> float:
        return (ns + self.UNIX_NS) / 1e9


def _starved_ramp(monkeypatch: pytest.MonkeyPatch, late_ms: int, stall_ms: int):  # type: ignore[no-untyped-def]
    """Joint 1 of an H1 twin on a 1 rad/s ramp of SYNCs 10 ms apart on the wire. This process
    takes them late in bunches (each up to ``late_ms`` after its wire time) and its dynamics
    thread wakes only every ``stall_ms`` meanwhile; then everything is on time. The measured
    velocity after each wake, and the twin."""
    import can

    from simulator import twin as twin_module
    from simulator.chain import SimChain

    clock = _Clock()
    monkeypatch.setattr(twin_module, "time", clock)
    twin = twin_module.ArmTwin()
    chain = SimChain(
        can.Bus(interface="virtual", channel=f"starved-{id(clock)}"), "H1",
        drive_factory=twin.drive_factory,
    )  # fmt: skip
    twin.bind(chain)  # no thread: the test wakes the twin itself
    twin._clock_ns = clock.ns
    q_start = twin._actual(0)[0]
    period_ns, step_rad, n = 10_000_000, 0.01, 72
    wire = [clock.ns + k * period_ns for k in range(1, n + 1)]
    late_ns = late_ms * 10**6
    # in bunches: each taken at the next multiple of late_ns after the first's wire time
    taken = [w + (late_ns - (w - wire[0]) % late_ns if late_ns and k < 40 else 0)
             for k, w in enumerate(wire)]  # fmt: skip
    velocity = []
    end = wire[-1] + 10**9
    k = 0
    while clock.ns < end:
        clock.ns += 10**6 if clock.ns > wire[40] else stall_ms * 10**6
        while k < n and taken[k] <= clock.ns:
            # the bus holds for 12 cycles, then ramps
            q = q_start + max(0, k - 11) * step_rad
            twin._command(0, q, 0.01, clock.unix_s(wire[k]))
            k += 1
        twin._advance(clock.ns)
        velocity.append(twin._actual(0)[1])
    chain.close()
    return np.array(velocity), twin, q_start + (n - 12) * step_rad


@pytest.mark.parametrize(
    ("late_ms", "stall_ms"), [(0, 1), (20, 1), (20, 25), (40, 9), (70, 1), (110, 3)]
)
def test_a_starved_twin_moves_as_its_setpoints_say(
    monkeypatch: pytest.MonkeyPatch, late_ms: int, stall_ms: int
) -> None:
    """The chaos run of 2026-12-17 measured joints at up to 2.4x their velocity limit, every
    streamed step within it: a starved simulator started each demand segment at its lagging
    clock, cutting the one before short, and dropped the time it could not integrate. Now a
    SYNC applies at its time on the wire, the twin integrates up to the next one's time and
    catches up on late time in longer steps, so the arm moves at the setpoints' 1 rad/s and
    ends where they end."""
    velocity, twin, q_end = _starved_ramp(monkeypatch, late_ms, stall_ms)
    assert twin.arm is not None
    limit = twin.arm.servos[0].velocity_limit_rad_s
    assert np.abs(velocity).max() <= 1.1, f"{np.abs(velocity).max():.2f} rad/s (limit {limit:.2f})"
    assert twin.dropped_steps == 0
    assert twin._actual(0)[0] == pytest.approx(q_end, abs=2e-3)
