"""Issue 11 end to end: the rows of its table on the simulated arm (tests/bus_rig.py).

Each unsafe trajectory is refused with one status naming point, joint, value and limit, and
the arm does not move; each way to wedge the bus is recovered from. The tests run in order on
one rig.
"""

from __future__ import annotations

import contextlib
import itertools
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from common.canbus.objects import POSITION_UNITS_PER_RAD
from common.fabric import keys
from common.fabric.messages import ModelInfo, Sequence, Status, Stop, Trajectory, TrajectoryPoint
from common.model.sequence import model_id, parse_sequence
from services.actuator_bus.check import TrajectoryRefused
from services.actuator_bus.client import execute_on_bus
from services.actuator_bus.executor import ActuatorBus, BusOptions
from services.actuator_bus.limits import bus_model
from tests.bus_rig import CYCLE_HZ, Rig, first_after, make_rig, ruckig_trajectory, wait_ready
from tests.conftest import wait_for

ROBOT = "absafety"
SEQUENCE = "H1-L3(pivot=90)-L3"
NAMES = ("joint_1", "joint_2", "joint_3")
#: a refused trajectory leaves every joint within this of where it was
STILL_RAD = 0.005
#: how long the arm is watched for holding still: bus cycles (one joint state each; 0.3 s)
STILL_CYCLES = round(0.3 * CYCLE_HZ)
H_VELOCITY = bus_model("x", SEQUENCE).limits[0].velocity_rad_s


@pytest.fixture(scope="module")
def state_file(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("bus") / "executing"


@pytest.fixture(scope="module")
def rig(zenoh_router, state_file: Path) -> Iterator[Rig]:
    with make_rig(zenoh_router, ROBOT, SEQUENCE, state_file=state_file) as r:
        wait_ready(r, 10.0)
        yield r


def _q(rig: Rig) -> list[float]:
    return list(rig.joint_state()["position"])


def _points(*rows) -> tuple[TrajectoryPoint, ...]:
    return tuple(TrajectoryPoint(t, tuple(q), tuple(v), tuple(a)) for t, q, v, a in rows)


def _row(name: str, q: list[float], model: str) -> Trajectory:
    """The trajectories of issue 11's table, from the measured position ``q``."""
    z = [0.0, 0.0, 0.0]

    def plus(dq0: float) -> list[float]:
        return [q[0] + dq0, q[1], q[2]]

    rows = {
        "t = [0, 0], +0.5 rad": ((0, q, z, z), (0, plus(0.5), z, z)),
        "t = [0, 0.01], +1 rad": ((0, q, z, z), (0.01, plus(1.0), z, z)),
        "a = 40 at t = 2": ((0, q, z, z), (2, plus(0.2), z, [40, 0, 0]), (4, plus(0.4), z, z)),
        "a = 8 at Q": ((0, q, z, z), (1, q, z, [8, 0, 0]), (2, q, z, z)),
        "last v = 1.2": ((0, q, z, z), (2, plus(0.5), [1.2, 0, 0], z)),
    }
    return Trajectory(model, NAMES, _points(*rows[name]))


def _states_after(rig: Rig, after: float, n: int, timeout_s: float = 10.0) -> list[dict]:
    """The joint states received after ``after`` (monotonic), once there are ``n`` of them.

    A window counted in the bus's cycles (it puts a joint state every cycle), not in wall
    time, which a loaded box stretches: what the arm did over ``n`` cycles is in them.
    """
    deadline = time.monotonic() + timeout_s
    while True:
        with rig.lock:
            states = [
                s for t, s in itertools.takewhile(lambda x: x[0] > after, reversed(rig.states))
            ]
        if len(states) >= n:
            return states[::-1]
        if time.monotonic() > deadline:
            raise AssertionError(f"{len(states)} joint states of {n} within {timeout_s:g} s")
        time.sleep(0.005)  # the poll interval of this wait


def _assert_refused_and_still(rig: Rig, t_sent: float, q0: list[float]) -> Status:
    t_refused, status = rig.wait_status(lambda s: s.reason.startswith("refused"), 5.0, t_sent)
    assert status.state == "idle"
    _states_after(rig, t_refused, STILL_CYCLES)  # a motion started anyway would show by then
    moved = np.abs(rig.positions_since(t_sent) - np.array(q0)).max()
    assert moved < STILL_RAD, f"the arm moved {moved:.4f} rad"
    assert rig.status().state == "idle"
    return status


@pytest.mark.parametrize(
    "row",
    [
        "t = [0, 0], +0.5 rad",
        "t = [0, 0.01], +1 rad",
        "a = 40 at t = 2",
        "a = 8 at Q",
        "last v = 1.2",
    ],
)
def test_unsafe_rows_are_refused_and_the_arm_holds(rig: Rig, row: str) -> None:
    model = rig.status().model_id
    q0 = _q(rig)
    t_sent = rig.send(_row(row, q0, model))
    status = _assert_refused_and_still(rig, t_sent, q0)
    refusal = status.extra["refusal"]  # one status naming point, joint, value and limit
    assert {"point", "value", "quantity"} <= refusal.keys()
    assert f"point {refusal['point']}" in status.reason
    if refusal["quantity"] != "t":  # a time is no joint's
        assert refusal["joint"] == "joint_1" and "joint_1" in status.reason
        assert f"{refusal['limit']:.4f}" in status.reason


def test_an_infinite_time_is_refused_by_the_bus_itself(rig: Rig) -> None:
    """1e400 never passes the message layer; built in code, the bus still refuses it."""
    q0 = _q(rig)
    bus = rig.service.bus
    trajectory = Trajectory(
        rig.status().model_id,
        NAMES,
        _points(
            (0, q0, [0] * 3, [0] * 3), (float("inf"), [q0[0] + 0.5, *q0[1:]], [0] * 3, [0] * 3)
        ),
    )
    t_sent = time.monotonic()
    with pytest.raises(TrajectoryRefused, match="not finite"):
        bus.execute(trajectory)
    _assert_refused_and_still(rig, t_sent, q0)


def test_a_stranger_cannot_widen_the_limits(rig: Rig) -> None:
    model = rig.status().model_id
    wide = [{"lower": -6.0, "upper": 6.0, "velocity": 20.0, "acceleration": 200.0, "jerk": 1e4}]
    info = ModelInfo.from_dict(
        {"model_id": model, "sequence": SEQUENCE, "dof": 3, "joint_names": list(NAMES),
         "limits": wide * 3}
    )  # fmt: skip
    bus = rig.service.bus
    models_seen = bus._model_gen  # +1 for every model message the bus takes in
    rig.put(keys.model_info(ROBOT), info)
    wait_for(
        lambda: rig.service._info == info and bus._model_gen > models_seen,
        10.0,
        "the bus to take the wide model/info in",
    )
    with bus._lock:  # held while it takes a model message in: that one is done
        assert bus.model.limits[0].velocity_rad_s == pytest.approx(H_VELOCITY)
    q0 = _q(rig)
    trajectory, path = ruckig_trajectory(
        model, q0, [q0[0] + 1.0, *q0[1:]], v_max=4.0, a_max=20.0, j_max=400.0, dt=0.01
    )
    assert path.duration < 0.8  # 1 rad in about half a second
    status = _assert_refused_and_still(rig, rig.send(trajectory), q0)
    assert status.extra["refusal"]["limit"] <= H_VELOCITY * 2 + 1e-6  # v or a of the hardware


def test_a_model_that_is_not_the_chain_is_refused(rig: Rig) -> None:
    current = rig.status().model_id
    other = "H1-L3-L3"  # the chain is H1-L3(pivot=90)-L3
    t_put = rig.put(
        keys.discovery_sequence(ROBOT), Sequence(other, model_id(parse_sequence(other)), ())
    )
    # the chain is read over SDO, which discovery's reads share: slow on a loaded box
    _, status = rig.wait_status(lambda s: s.reason.startswith("refused model"), 15.0, t_put)
    assert "node 2 is L3(pivot=90), the model says L3" in status.reason
    assert status.state == "idle" and status.model_id == current
    assert rig.service.bus.model.model_id == current


def test_accepted_trajectory_streams_within_the_velocity_limit(rig: Rig) -> None:
    model = rig.status().model_id
    q0 = _q(rig)
    goal = [q0[0] + 0.6, q0[1] - 0.4, q0[2] + 0.5]
    trajectory, path = ruckig_trajectory(model, q0, goal, v_max=H_VELOCITY, dt=0.01)
    answer = execute_on_bus(rig.client, ROBOT, trajectory)
    assert answer.accepted and answer.state == "executing"
    t_sent = time.monotonic()
    rig.wait_status(lambda s: s.reason == "trajectory done", path.duration + 5.0, t_sent - 0.5)
    # The RPDO1 targets on the wire, node 1: their steps over the cycle period.
    wall0 = time.time() - (time.monotonic() - t_sent) - 1.0
    targets = np.array([x for t, n, x in list(rig.rpdo) if n == 1 and t > wall0])
    velocity = np.diff(targets) * CYCLE_HZ
    quantum = 2 / POSITION_UNITS_PER_RAD * CYCLE_HZ
    assert len(targets) > path.duration * CYCLE_HZ * 0.9
    assert np.abs(velocity).max() <= H_VELOCITY * (1 + 1e-4) + quantum
    assert np.abs(velocity).max() > 0.8 * H_VELOCITY  # it did go fast


def test_the_client_reports_a_refusal_with_its_reason(rig: Rig) -> None:
    q0 = _q(rig)
    answer = execute_on_bus(
        rig.client, ROBOT, _row("t = [0, 0.01], +1 rad", q0, rig.status().model_id)
    )
    assert not answer.accepted and answer.reason.startswith("refused")
    assert answer.refusal is not None and answer.refusal["quantity"] == "velocity"
    # the same refusal twice is answered twice (a status is put for every refusal)
    again = execute_on_bus(
        rig.client, ROBOT, _row("t = [0, 0.01], +1 rad", q0, rig.status().model_id)
    )
    assert again.reason == answer.reason


@contextlib.contextmanager
def _bringup_worker_idle(bus: ActuatorBus) -> Iterator[threading.Event]:
    """Set once the bus's bring-up worker next waits for a model with no time-out: it has
    decided on every model queued before, after its settle time (bringup.bring_up_worker).

    A spy on ``bus._models.get``, which the worker looks up at every call.
    """
    models = bus._models
    real_get = models.get
    idle = threading.Event()

    def get(block: bool = True, timeout: float | None = None) -> Any:
        if timeout is None:
            idle.set()
        return real_get(block, timeout)

    models.get = get  # type: ignore[method-assign]
    try:
        yield idle
    finally:
        del models.get


def test_the_same_model_named_again_brings_nothing_up_and_stops_nothing(rig: Rig) -> None:
    """Discovery's sequence and modelgen's info name one model one after the other; the
    second, queued while the first came up, must not bring the drives up again nor stop a
    trajectory on them (seen as a refusal 0.7 s after "ready", and as "new model" stops)."""
    bus = rig.service.bus
    model = rig.status().model_id
    q0 = _q(rig)
    trajectory, path = ruckig_trajectory(
        model, q0, [q0[0] + 0.3, *q0[1:]], v_max=H_VELOCITY / 2, dt=0.01
    )
    assert execute_on_bus(rig.client, ROBOT, trajectory).accepted
    t0 = time.monotonic()
    with _bringup_worker_idle(bus) as worker_idle:
        bus._models.put(bus_model(model, SEQUENCE, None))  # as if queued during the bring-up
        rig.put(keys.discovery_sequence(ROBOT), Sequence(SEQUENCE, model, ()))
        _, done = rig.wait_status(lambda s: "done" in s.reason, path.duration + 5.0, t0)
        assert done.state == "idle"
        # past the worker's settle time: it has decided on the queued model
        assert worker_idle.wait(10.0), "the bring-up worker did not take the queued model"
    t_idle = time.monotonic()
    published = bus._published  # what the bus said last, put before the worker went idle
    assert published is not None and (published.state, published.reason) == (
        done.state,
        done.reason,
    )
    _states_after(rig, t_idle, 5)  # and what it said before those states has come here
    with rig.lock:
        reasons = [s.reason for t, s in rig.statuses if t >= t0]
    assert not [r for r in reasons if "bringing up" in r or "new model" in r], reasons
    assert rig.status().state == "idle" and rig.service.bus.model.model_id == model


def test_45000_points_without_a_false_loss(rig: Rig) -> None:
    model = rig.status().model_id
    q0 = _q(rig)
    trajectory, _ = ruckig_trajectory(model, q0, [q0[0] + 0.05, *q0[1:]], v_max=1.1e-4, dt=0.01)
    assert len(trajectory.points) >= 45_000
    t_sent = rig.send(trajectory)
    t_executing, status = rig.wait_status(
        lambda s: s.state == "executing" or s.reason.startswith("refused"), 30.0, t_sent
    )
    assert status.state == "executing", status.reason
    _states_after(rig, t_executing, round(CYCLE_HZ))  # a second of streaming, in cycles
    with rig.lock:
        faults = [s for t, s in rig.statuses if t > t_sent and s.state == "fault"]
    assert not faults, faults
    assert rig.service.bus.state == "executing"  # it streams on
    t_stop = rig.put(keys.bus_stop(ROBOT), Stop("test"))
    _, status = rig.wait_status(lambda s: s.state == "idle", 5.0, t_stop)
    assert status.reason.startswith("stopped")


def test_executing_leaves_a_marker_and_a_restarted_bus_says_it_aborted(
    rig: Rig, state_file: Path
) -> None:
    import can

    model = rig.status().model_id
    q0 = _q(rig)
    trajectory, _ = ruckig_trajectory(model, q0, [q0[0] - 0.3, *q0[1:]], v_max=0.5)
    t_sent = rig.send(trajectory)
    rig.wait_status(lambda s: s.state == "executing", 5.0, t_sent)
    assert state_file.exists()  # what a SIGKILL would leave behind
    marker = state_file.read_text()
    rig.wait_status(lambda s: s.reason == "trajectory done", 5.0, t_sent)
    assert not state_file.exists()  # cleared before that status was put
    # A new bus process finds the marker of one killed mid-trajectory: its first word.
    killed = state_file.with_name("killed")
    killed.write_text(marker)
    first: list[Status] = []
    bus = ActuatorBus(
        can.Bus(interface="virtual", channel=f"restart-{time.monotonic_ns()}"),
        first.append,
        lambda _: None,
        BusOptions(state_file=killed),
    )
    try:
        assert first[0].state == "fault"
        assert first[0].reason.startswith("aborted: restarted during a trajectory")
        assert f"{len(trajectory.points)} points" in first[0].reason
        assert not killed.exists()
    finally:
        bus.close()


def test_an_exception_in_the_cycle_faults_stops_and_stop_clears_it(rig: Rig) -> None:
    model = rig.status().model_id
    q0 = _q(rig)
    trajectory, _ = ruckig_trajectory(model, q0, [q0[0] + 0.4, *q0[1:]], v_max=0.5)
    drives = rig.service.bus.drives
    real = drives.send_targets
    calls = {"n": 0}

    def failing(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] <= 3:
            raise ValueError("cannot convert float NaN to integer")  # what 1e400 did
        return real(*args, **kwargs)

    t_sent = rig.send(trajectory)
    t_executing, _ = rig.wait_status(lambda s: s.state == "executing", 5.0, t_sent)
    # under way: joint_1 measured at 80 % of the trajectory's top speed (0.5 rad/s)
    moving = first_after(rig.lock, rig.states, lambda s: s["velocity"][0] > 0.4, t_executing, 5.0)
    assert moving is not None, "the arm did not get going"
    drives.send_targets = failing  # type: ignore[method-assign]
    try:
        t_fault, fault = rig.wait_status(lambda s: s.state == "fault", 2.0, t_sent)
        assert "internal error in the cycle" in fault.reason and "NaN" in fault.reason
        # a second of the fault, counted in cycles: at rest, and it says so and holds
        states = _states_after(rig, t_fault, round(CYCLE_HZ))
        assert np.abs([s["velocity"] for s in states[-10:]]).max() < 0.02  # at rest
        assert rig.status().state == "fault" and rig.service.bus.state == "fault"
    finally:
        drives.send_targets = real  # type: ignore[method-assign]
    t_stop = rig.put(keys.bus_stop(ROBOT), Stop("clear"))
    wait_ready(rig, 10.0, t_stop)


def test_stop_clears_a_false_loss(rig: Rig) -> None:
    q0 = _q(rig)
    t0 = time.monotonic()
    rig.service.bus.drives._fault(2, "lost: injected (a false loss)", lost=True)
    t_fault, fault = rig.wait_status(lambda s: s.state == "fault", 2.0, t0)
    assert "module 3 (node 3, L): lost: injected" in fault.reason
    # the loss in effect, what the stop is to clear: joint_3 is gone from the joint states
    lost = first_after(rig.lock, rig.states, lambda s: s["name"] == list(NAMES[:2]), t_fault, 5.0)
    assert lost is not None, "joint_3 is still in the joint states"
    t_stop = rig.put(keys.bus_stop(ROBOT), Stop("it is there"))
    t_ready, _ = rig.wait_status(lambda s: s.reason.startswith("ready"), 10.0, t_stop)
    wait_ready(rig, 10.0, t_stop)
    # measured since the drives are up again: every joint, where the arm was
    states = _states_after(rig, t_ready, 5)
    assert [s["name"] for s in states] == [list(NAMES)] * len(states)
    assert np.abs(np.array([s["position"] for s in states]) - q0).max() < 0.02


def test_a_cycle_that_keeps_failing_asks_to_exit(rig: Rig) -> None:
    drives = rig.service.bus.drives
    real = drives.send_targets

    def broken(*args, **kwargs):
        raise OSError("the CAN interface is gone")

    t0 = time.monotonic()
    drives.send_targets = broken  # type: ignore[method-assign]
    try:
        # targets go out every cycle while holding, so the hold fails too
        deadline = time.monotonic() + 5.0
        while rig.service.fatal is None and time.monotonic() < deadline:
            time.sleep(0.02)
        assert rig.service.fatal is not None and "cannot recover" in rig.service.fatal
        assert rig.service.service.stop_event.is_set()  # main() returns, the process exits 70
        _, status = rig.wait_status(lambda s: "cannot recover, exiting" in s.reason, 2.0, t0)
        assert status.state == "fault"
    finally:
        drives.send_targets = real  # type: ignore[method-assign]
