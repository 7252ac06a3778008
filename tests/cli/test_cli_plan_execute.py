"""``moirs plan --execute`` returns when the motion has ended, with its outcome (issue 24 item 2).

The whole chain in this process, as tests/bus/test_bus_plan_execute.py has it: the simulated arm
with its dynamics, discovery, modelgen, the planner and the actuator bus on real Zenoh. The
bus's own state when the command returns says whether it waited: idle with "trajectory
done" after a wait, still executing after ``--no-wait``.
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Iterator

import numpy as np
import pytest
import zenoh

from common.fabric import keys
from common.fabric.messages import Status, Stop
from common.fabric.service import Service
from moirs.cli import main as moirs_main
from moirs.exits import ExitCode
from services.actuator_bus.client import _answer, motion_outcome
from services.modelgen.service import Modelgen
from services.planner.service import Planner
from tests.bus_rig import Rig, make_rig, ruckig_trajectory
from tests.interrupting import assert_clean, interrupt

ROBOT = "cliexec"
SEQUENCE = "H1-L3(pivot=90)-L3"
HOME = [-2.0, 0.0, 0.0]
FAR = [2.0, -1.0, 1.4]  # about 4 s of motion from HOME (joint_1 turns at 1.28 rad/s at most)


@pytest.fixture(scope="module")
def rig(zenoh_router) -> Iterator[Rig]:
    sessions = [zenoh.open(zenoh_router.client_config()) for _ in range(2)]  # type: ignore[attr-defined]
    with (
        make_rig(zenoh_router, ROBOT, SEQUENCE) as r,
        Service(sessions[0], ROBOT, "modelgen", handle_signals=False) as gen_svc,
        Service(sessions[1], ROBOT, "planner", handle_signals=False) as plan_svc,
    ):
        gen = Modelgen(gen_svc)
        gen.start()
        gen_svc.subscribe(keys.discovery_sequence(ROBOT), gen.on_sample)
        gen.submit(SEQUENCE)
        planner = Planner(plan_svc)
        planner.start()
        deadline = time.monotonic() + 60.0
        while planner.model is None or not r.status().reason.startswith("ready"):
            assert time.monotonic() < deadline, "the planner or the bus did not get the model"
            time.sleep(0.05)
        yield r
    for session in sessions:
        session.close()


@pytest.fixture
def common(rig: Rig, zenoh_router) -> list[str]:
    # every test starts with the arm at rest: the bus idle, and the measured joints settled
    # (they trail the setpoints for a moment; a plan from a moving start is refused)
    deadline = time.monotonic() + 30.0
    while rig.status().state != "idle" or not _settled(rig):
        assert time.monotonic() < deadline, f"the bus stays {rig.status()}"
    return ["--robot", ROBOT, "--connect", zenoh_router.endpoint, "--reply-timeout", "30"]


def _bus(rig: Rig) -> tuple[str, str]:
    """The bus's own state and reason, read from the executor in this process."""
    assert rig.service is not None
    return rig.service.bus.state, rig.service.bus.reason


def _settled(rig: Rig) -> bool:
    t = time.monotonic()
    before = _position_after(rig, t)
    time.sleep(0.2)
    return bool(np.abs(_position_after(rig, time.monotonic()) - before).max() < 1e-3)


def _position_after(rig: Rig, t: float) -> np.ndarray:
    deadline = time.monotonic() + 5.0
    while True:
        rows = rig.positions_since(t)
        if len(rows):
            return rows[0]
        assert time.monotonic() < deadline, "no joint state after the command returned"
        time.sleep(0.01)


def _go(common: list[str], goal: list[float], *extra: str) -> int:
    return moirs_main(["plan", "--joints", ",".join(map(str, goal)), "--execute", *extra, *common])


def test_execute_returns_at_the_goal_with_done(rig: Rig, common: list[str], capsys) -> None:
    code = _go(common, FAR, "--json")
    bus_then = _bus(rig)  # the bus itself, in this process: no message in between
    captured = capsys.readouterr()
    assert code == ExitCode.OK, captured.err
    doc = json.loads(captured.out)
    assert doc["stats"]["bus"]["accepted"] is True
    assert doc["motion"]["outcome"] == "done" and doc["motion"]["reason"] == "trajectory done"
    assert doc["motion"]["elapsed_s"] >= 0.8 * doc["stats"]["duration_s"]
    assert bus_then == ("idle", "trajectory done")
    assert "executing" in captured.err  # it said what it waits for

    code = _go(common, HOME)
    out = capsys.readouterr().out
    assert code == ExitCode.OK and "the actuator bus accepted it" in out
    assert "motion done in" in out.splitlines()[-1]


def test_no_wait_returns_at_acceptance(rig: Rig, common: list[str], capsys) -> None:
    code = _go(common, FAR, "--no-wait")
    returned, bus_then = time.monotonic(), _bus(rig)
    assert code == ExitCode.OK
    assert "motion done" not in capsys.readouterr().out
    assert bus_then[0] == "executing"  # still on its way
    rig.wait_status(lambda s: s.reason == "trajectory done", 30.0, after=returned)
    assert _go(common, HOME) == ExitCode.OK


def test_a_busy_bus_refuses_with_code_3_and_a_json_error(
    rig: Rig, common: list[str], capsys
) -> None:
    # a slow motion of the bus's own (7 s), so that the bus is surely busy when the plan comes
    start = _position_after(rig, time.monotonic())
    model_id = rig.status().model_id
    slow, _ = ruckig_trajectory(model_id, start, FAR if not _at_far(rig) else HOME, v_max=0.2)
    sent = rig.send(slow)
    rig.wait_status(lambda s: s.state == "executing", 10.0, after=sent)
    code = _go(common, HOME, "--json")
    refused = time.monotonic()
    captured = capsys.readouterr()
    assert code == ExitCode.REFUSED, captured
    error = json.loads(captured.out)["error"]
    assert error["kind"] == "bus_refused" and "busy" in error["message"]
    assert error["details"]["accepted"] is False and error["exit_code"] == 3
    assert "moirs plan: error: the actuator bus refused the plan: refused: busy" in captured.err
    rig.put(keys.bus_stop(ROBOT), Stop(reason="end of the test"))
    rig.wait_status(lambda s: s.reason.startswith("stopped"), 30.0, after=refused)


def test_a_stopped_motion_exits_5_with_the_reason(rig: Rig, common: list[str], capsys) -> None:
    t0 = time.monotonic()
    codes: list[int] = []
    goal = HOME if _at_far(rig) else FAR
    runner = threading.Thread(target=lambda: codes.append(_go(common, goal)))
    runner.start()
    rig.wait_status(lambda s: s.state == "executing", 30.0, after=t0)
    rig.put(keys.bus_stop(ROBOT), Stop(reason="test stop"))
    runner.join(60.0)
    assert codes == [ExitCode.STOPPED]
    err = capsys.readouterr().err
    assert "moirs plan: the motion ended in stopped: stopped (stop requested: test stop)" in err


def test_ctrl_c_stops_the_arm_and_exits_130(
    rig: Rig, common: list[str], subprocess_env: dict[str, str]
) -> None:
    goal = HOME if _at_far(rig) else FAR
    t0 = time.monotonic()
    argv = ["plan", "--joints", ",".join(map(str, goal)), "--execute", *common]
    result = interrupt(argv, "moirs plan: executing", subprocess_env)
    assert_clean(result, "moirs plan: stopping the arm (bus/stop)")
    assert "moirs plan: stopping the arm (bus/stop)" in result.after
    rig.wait_status(lambda s: "moirs plan interrupted (Ctrl-C)" in s.reason, 10.0, after=t0)


def _at_far(rig: Rig) -> bool:
    return bool(np.abs(np.asarray(rig.joint_state()["position"]) - FAR).max() < 0.1)


def test_a_refusal_is_read_before_the_state() -> None:
    # a busy bus refuses in state "executing": that is no acceptance (issue 24)
    busy = _answer(Status("executing", "refused: busy (executing); stop first"))
    assert busy is not None and not busy.accepted and busy.reason.startswith("refused: busy")
    started = _answer(Status("executing", "trajectory of 11 points, 0.20 s"))
    assert started is not None and started.accepted
    assert _answer(Status("idle", "trajectory done")) is None


@pytest.mark.parametrize(
    ("state", "reason", "outcome"),
    [
        ("idle", "trajectory done", "done"),
        ("idle", "stopped (stop requested)", "stopped"),
        ("idle", "ready: 3 drives of H1-L1-L1 in CSP at 100 Hz", "stopped"),
        ("fault", "joint_2 lost; stopping joint_1", "fault"),
        ("executing", "refused: busy (executing); stop first", None),
        ("stopping", "stop requested", None),
    ],
)
def test_how_a_status_ends_a_motion(state: str, reason: str, outcome: str | None) -> None:
    assert motion_outcome(Status(state, reason)) == outcome
