"""The actuator bus against the simulated arm: real CAN frames on a virtual bus, real Zenoh.

One rig for the module (tests/bus_rig.py): the tests run in order on it, the last one unplugs
a module.
"""

from __future__ import annotations

import time
from collections.abc import Iterator

import numpy as np
import pytest

from common.canbus.objects import POSITION_UNITS_PER_RAD
from common.fabric import keys
from common.fabric.messages import Stop, Trajectory, TrajectoryPoint
from common.fabric.service import put
from common.model.catalogue import default_catalogue
from services.actuator_bus.limits import hardware_limits
from tests.bus_rig import Rig, make_rig, ruckig_trajectory, wait_ready
from tests.conftest import wait_for

ROBOT = "abtest"
SEQUENCE = "H1-L3(pivot=90)-L3"
CYCLE_HZ = 100.0
#: docs/actuator-bus.md §Tracking: the measured path stays this close to the planned one
TRACKING_BOUND_RAD = 0.03
GOAL_TOLERANCE_RAD = 0.02


@pytest.fixture(scope="module")
def rig(zenoh_router) -> Iterator[Rig]:
    with make_rig(zenoh_router, ROBOT, SEQUENCE, cycle_hz=CYCLE_HZ) as r:
        yield r


def test_drives_come_up_and_joint_states_flow(rig: Rig) -> None:
    status = wait_ready(rig)
    assert status.model_id.startswith("mod3-")
    # The rate by the bus's own stamps over one second: a busy machine delays the delivery
    # of joint states to this test (23 in a 0.5 s window of arrival once), not the bus.
    start_ns = rig.joint_state()["stamp_ns"]
    end_ns = start_ns + 1_000_000_000
    wait_for(lambda: rig.joint_state()["stamp_ns"] > end_ns, 10.0, "a joint state 1 s later")
    with rig.lock:
        recent = [s for _, s in rig.states if start_ns < s["stamp_ns"] <= end_ns]
    assert len(recent) > CYCLE_HZ * 0.6  # one joint state per cycle, give or take
    state = recent[-1]
    assert state["name"] == ["joint_1", "joint_2", "joint_3"]
    assert len(state["position"]) == len(state["velocity"]) == len(state["effort"]) == 3
    assert np.all(np.abs(state["velocity"]) < 1e-3)  # holding still


def test_executes_to_the_goal_and_tracks_the_plan(rig: Rig) -> None:
    model_id = wait_ready(rig).model_id
    q0 = rig.joint_state()["position"]
    goal = [0.8, -0.7, 1.0]
    trajectory, path = ruckig_trajectory(model_id, q0, goal)
    wall_sent = time.time()
    t_sent = rig.send(trajectory)
    t_exec, executing = rig.wait_status(lambda s: s.state == "executing", 2.0, t_sent)
    # the motion starts when the bus has checked it (its status says so), not when it was sent
    wall_started = wall_sent + (t_exec - t_sent)
    # "trajectory of N points, D s": D includes the start move from the held setpoint to the
    # first point (the servo's sag, docs/actuator-bus.md §Checks), which delays the plan
    start_move_s = float(executing.reason.rsplit(", ", 1)[1].split()[0]) - path.duration
    assert 0.0 <= start_move_s < 0.5
    t_done, _ = rig.wait_status(
        lambda s: s.state == "idle" and s.reason == "trajectory done", path.duration + 3.0, t_sent
    )
    # "done" is the setpoints'; the arm follows them a few cycles behind
    wait_for(
        lambda: np.abs(np.array(rig.joint_state()["position"]) - goal).max() < GOAL_TOLERANCE_RAD,
        3.0,
        f"the arm at {goal} within {GOAL_TOLERANCE_RAD} rad",
    )
    # Tracking: each measured sample is near the plan within a few cycles of its time. The
    # time is the bus's own stamp of the TPDOs (wall clock, like python-can's), so a loaded
    # machine's delay in delivering joint states to this test does not count as lag.
    with rig.lock:
        during = [
            (s["stamp_ns"] / 1e9 - wall_started - start_move_s, s["position"])
            for t, s in rig.states
            if t_sent < t < t_done
        ]
    assert len(during) > path.duration * CYCLE_HZ * 0.6
    plan = np.array(
        [
            path.at_time(min(max(t, 0.0), path.duration))[0]
            for t in np.arange(-0.1, path.duration + 0.1, 0.002)
        ]
    )
    plan_t = np.arange(-0.1, path.duration + 0.1, 0.002)
    worst = 0.0
    for t, q in during:
        # The bus starts when the trajectory reaches it, a little after it was sent, and
        # its setpoints lead the measured positions by two cycles.
        window = plan[(plan_t > t - 0.1) & (plan_t < t + 0.02)]
        if not len(window):  # outside the plan (a start move, a late start): its nearest end
            window = plan[[int(np.argmin(np.abs(plan_t - t)))]]
        worst = max(worst, float(np.min(np.max(np.abs(window - np.array(q)), axis=1))))
    assert worst < TRACKING_BOUND_RAD


@pytest.mark.parametrize("case", ["stale", "position", "velocity", "start"])
def test_refuses_with_a_reason(rig: Rig, case: str) -> None:
    model_id = wait_ready(rig).model_id if rig.status().state != "idle" else rig.status().model_id
    q0 = list(rig.joint_state()["position"])
    trajectory, _ = ruckig_trajectory(model_id, q0, [q0[0] + 0.2, q0[1], q0[2]])
    points = list(trajectory.points)
    if case == "stale":
        trajectory = Trajectory("mod3-000000000000", trajectory.joint_names, trajectory.points)
        expected = "mod3-000000000000"
    elif case == "position":
        p = points[-1]
        points[-1] = TrajectoryPoint(p.t, (3.5, *p.q[1:]), p.v, p.a)  # past 170°
        trajectory = Trajectory(model_id, trajectory.joint_names, tuple(points))
        expected = "position 3.5000 rad over its upper limit 2.9671 rad"
    elif case == "velocity":
        p = points[1]
        points[1] = TrajectoryPoint(p.t, p.q, (p.v[0], 5.0, p.v[2]), p.a)  # L: 2.1 rad/s
        trajectory = Trajectory(model_id, trajectory.joint_names, tuple(points))
        expected = "joint_2 velocity 5.0000 rad/s over its limit 2.1258 rad/s"
    else:
        trajectory, _ = ruckig_trajectory(model_id, [q0[0] + 0.3, q0[1], q0[2]], q0)
        expected = "from the measured position"
    t_sent = rig.send(trajectory)
    _, status = rig.wait_status(lambda s: s.reason.startswith("refused"), 2.0, t_sent)
    assert expected in status.reason
    assert status.state == "idle"
    time.sleep(0.05)
    assert rig.status().state == "idle"  # nothing moved


def test_stop_decelerates_within_the_jerk_limit(rig: Rig) -> None:
    model_id = rig.status().model_id
    q0 = rig.joint_state()["position"]
    trajectory, path = ruckig_trajectory(model_id, q0, [-0.8, 0.9, -1.0], v_max=0.9)
    t_sent = rig.send(trajectory)
    rig.wait_status(lambda s: s.state == "executing", 2.0, t_sent)
    # moving fast (0.5 rad/s or more on some joint), well before the end of the plan
    wait_for(lambda: np.abs(rig.joint_state()["velocity"]).max() > 0.5, 3.0, "0.5 rad/s")
    t_stop = time.monotonic()
    put(rig.client, keys.bus_stop(ROBOT), Stop("test"))
    rig.wait_status(lambda s: s.state == "stopping", 1.0, t_stop)
    t_idle, status = rig.wait_status(lambda s: s.state == "idle", 3.0, t_stop)
    assert status.reason.startswith("stopped")
    assert t_idle - t_stop < path.duration - 0.6  # it did stop early
    wait_for(lambda: np.abs(rig.joint_state()["velocity"]).max() < 0.01, 3.0, "the arm at rest")
    # The commanded targets (RPDO1 frames on the bus) around the stop: jerk by differences.
    period = 1.0 / CYCLE_HZ
    quantisation = 8 / POSITION_UNITS_PER_RAD / period**3  # 1 µrad steps, 3rd difference
    stop_wall = time.time() - (time.monotonic() - t_stop)
    kinds = [u[0] for u in SEQUENCE.split("-")]
    for node in (1, 2, 3):
        jerk_limit = hardware_limits(default_catalogue().actuators[kinds[node - 1]]).jerk_rad_s3
        q = np.array(
            [
                x
                for t, n, x in list(rig.rpdo)
                if n == node and t > stop_wall - 0.1 and t < stop_wall + 1.5
            ]
        )
        jerk = np.diff(q, 3) / period**3
        assert np.max(np.abs(jerk)) <= jerk_limit * 1.05 + quantisation


def test_a_new_model_while_executing_stops_then_brings_it_up(rig: Rig) -> None:
    """A module plugged mid-motion: the smooth stop, then the new model. It used to end in a
    following error: the simulator rebuilt its dynamics on its own thread (0.1-0.5 s without
    a step) and zeroed the moving joints' velocities; now it builds beside the motion."""
    status = rig.status()
    q0 = rig.joint_state()["position"]
    # At least 0.6 rad per joint at 0.1 rad/s (6 s or more), wherever the module's earlier
    # tests left the arm: the motion outlasts the plug's way through discovery even with
    # both cores busy (a goal near q0 ended before the new model came, and nothing stopped).
    goal = [0.6 if q <= 0.0 else -0.6 for q in q0]
    trajectory, _ = ruckig_trajectory(status.model_id, q0, goal, v_max=0.1)
    t_sent = rig.send(trajectory)
    rig.wait_status(lambda s: s.state == "executing", 5.0, t_sent)
    rig.chain.plug("L1")
    _, stopping = rig.wait_status(lambda s: s.state != "executing", 10.0, t_sent)
    assert stopping.state == "stopping" and "new model" in stopping.reason, stopping
    ready = wait_ready(rig, 20.0, t_sent)
    assert ready.model_id.startswith("mod4-")
    names = ["joint_1", "joint_2", "joint_3", "joint_4"]
    wait_for(lambda: rig.joint_state()["name"] == names, 3.0, f"joint states of {names}")


def test_unplug_mid_motion_faults_and_the_rest_come_to_rest(rig: Rig) -> None:
    status = rig.status()
    assert status.state == "idle" and status.model_id.startswith("mod4-"), status
    q0 = rig.joint_state()["position"]
    trajectory, _ = ruckig_trajectory(status.model_id, q0, [-0.5, 0.2, -0.4, 0.8], v_max=0.8)
    t_sent = rig.send(trajectory)
    rig.wait_status(lambda s: s.state == "executing", 5.0, t_sent)
    wait_for(lambda: np.abs(rig.joint_state()["velocity"]).max() > 0.3, 3.0, "0.3 rad/s")
    t_unplug = time.monotonic()
    rig.chain.unplug(3)  # modules 3 and 4 leave the bus
    t_fault, fault = rig.wait_status(lambda s: s.state == "fault", 5.0, t_unplug)
    # The loss is counted in the bus's cycles against the other nodes' frames (10 cycles,
    # docs/actuator-bus.md §Faults), so a starved process takes longer in seconds: within
    # 3 heartbeat periods on a quiet machine, within a second with both cores busy.
    assert t_fault - t_unplug <= 1.0
    # the first module gone is named first; the one behind it went with it
    assert fault.reason.startswith("module 3 (node 3, L): lost")
    assert "module 4 (node 4, L): lost" in fault.reason
    assert "stopping joint_1, joint_2" in fault.reason
    # The remaining joints come to rest, and stay there, while the fault holds.
    wait_for(
        lambda: np.abs(rig.joint_state()["velocity"][:2]).max() < 0.01, 3.0, "joints 1-2 at rest"
    )
    state = rig.joint_state()
    if rig.status().state == "fault":
        assert state["name"] == ["joint_1", "joint_2"]
    # Discovery sees the shorter chain, the model is rebuilt: ready again, nothing lingers.
    ready = wait_ready(rig, 20.0, t_fault)
    assert ready.model_id.startswith("mod2-")
    names = ["joint_1", "joint_2"]
    wait_for(lambda: rig.joint_state()["name"] == names, 3.0, f"joint states of {names}")
