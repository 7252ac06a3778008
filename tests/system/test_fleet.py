"""A fleet on one computer (issue 22 item 4): ``moirs up --fleet N`` / ``--cell NAME=SEQUENCE``.

Each cell is its own robot name, with its own simulator and services on the one router; the
cells share nothing but the router. The system test runs two different arms and checks that
they are apart: each gets its own model, a motion of one is the other's news only as far as
its keys say (none), and an unplug on one leaves the other's model and readiness alone.
"""

from __future__ import annotations

import argparse
import json
import threading
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from common.fabric import keys
from common.fabric.messages import PlanRequest, Trajectory
from common.fabric.service import request
from moirs.commands import up
from moirs.harness import UpProcess, get_bytes
from services.actuator_bus.client import MotionWatch

LEFT, RIGHT = "left", "right"
CELLS = ((LEFT, "H1-L4"), (RIGHT, "H1-L3(pivot=90,port=45)-L1"))
GOAL_TOLERANCE_RAD = 0.01
#: the held arm sags a little under gravity on a busy machine (test_bus_issue20.py)
HOLD_RAD = 0.02


def _args(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    up.add_arguments(parser)
    return parser.parse_args(list(argv))


def test_fleet_names_its_cells_after_the_robot_and_keeps_their_logs_apart(
    tmp_path: Path,
) -> None:
    args = _args("--fleet", "3", "--robot", "farm", "--log-dir", str(tmp_path))
    cells = up.cells(args)
    assert [c.robot for c in cells] == ["farm1", "farm2", "farm3"]
    assert {c.sequence for c in cells} == {up.DEFAULT_SEQUENCE}
    assert [c.log_dir for c in cells] == [tmp_path / f"farm{i}" for i in (1, 2, 3)]
    assert all(c.record is not None and c.record.parent == c.log_dir for c in cells)
    installed = {"sim", "discovery", "modelgen", "planner", "actuator-bus", "record"}
    children = [ch for c in cells for ch in up._children(args, "tcp/127.0.0.1:1", installed, c)]
    labels = [ch.label for ch in children]
    assert len(labels) == len(set(labels)) == 3 * 6  # unique: the supervisor keys on them
    for child in children:
        robot = child.argv[child.argv.index("--robot") + 1]
        assert child.label == f"{robot}/{child.name}"
        assert child.log_path.parent == tmp_path / robot


def test_one_robot_is_as_before(tmp_path: Path) -> None:
    args = _args("--log-dir", str(tmp_path), "--no-record")
    (cell,) = up.cells(args)
    assert (cell.robot, cell.log_dir, cell.record, cell.in_fleet) == ("arm", tmp_path, None, False)
    children = up._children(args, "tcp/127.0.0.1:1", {"sim", "planner"})
    assert [c.label for c in children] == ["sim", "planner"]


def test_cells_name_their_own_arms(tmp_path: Path) -> None:
    args = _args("--cell", "a=H1-L4", "--cell", " b = L1 ", "--log-dir", str(tmp_path))
    assert [(c.robot, c.sequence) for c in up.cells(args)] == [("a", "H1-L4"), ("b", "L1")]


@pytest.mark.parametrize(
    ("argv", "says"),
    [
        (("--cell", "a=H1-L4", "--cell", "a=L1"), "a given twice"),
        (("--cell", "a"), "'a': expected NAME=SEQUENCE"),
        (("--cell", "a=H9"), "robot a:"),
        (("--cell", "a/b=L1"), "not a single Zenoh key chunk"),
        (("--fleet", "2", "--ros2"), "--ros2 serve(s) one robot"),
        (("--fleet", "2", "--record", "x.mcap"), "--record x.mcap: a fleet records each cell"),
        (("--cell", "a=L1", "--sequence", "H1-L4"), "--sequence H1-L4: each --cell names"),
        (("--robot", "x", "--cell", "a=L1"), "--robot x: each --cell names its robot"),
    ],
)
def test_a_bad_fleet_is_refused_with_its_value(argv: tuple[str, ...], says: str) -> None:
    with pytest.raises(ValueError, match=None) as caught:
        up.cells(_args(*argv))
    assert says in str(caught.value)


def test_a_fleet_size_out_of_range_is_a_usage_error() -> None:
    for bad in ("0", "-1", "2.5", "65"):
        with pytest.raises(SystemExit):
            _args("--fleet", bad)


def _joint_states(up_process: UpProcess, robot: str) -> tuple[list[np.ndarray], threading.Lock]:
    seen: list[np.ndarray] = []
    lock = threading.Lock()

    def on_state(sample: Any) -> None:
        with lock:
            seen.append(np.array(json.loads(sample.payload.to_bytes())["position"]))

    up_process.session.declare_subscriber(keys.bus_joint_states(robot), on_state)
    return seen, lock


@pytest.mark.slow
def test_two_cells_on_one_router_are_apart(tmp_path: Path) -> None:
    with UpProcess(tmp_path, cells=CELLS, capture=True) as fleet:
        ids = {robot: fleet.wait_ready(timeout_s=240, robot=robot) for robot, _ in CELLS}
        for robot, sequence in CELLS:
            info = json.loads(get_bytes(fleet.session, keys.model_info(robot)) or b"{}")
            assert info.get("model_id") == ids[robot], (robot, info)
            assert info.get("sequence") == sequence
        assert ids[LEFT] != ids[RIGHT]
        right_states, right_lock = _joint_states(fleet, RIGHT)
        left_states, left_lock = _joint_states(fleet, LEFT)
        right_statuses: list[str] = []
        fleet.session.declare_subscriber(
            keys.bus_status(RIGHT),
            lambda s: right_statuses.append(json.loads(s.payload.to_bytes()).get("state")),
        )
        # the left arm moves; the right one is never told to
        goal = [0.3, 0.3]
        with MotionWatch(fleet.session, LEFT) as watch:
            plan = PlanRequest.from_dict(
                {"goal": {"joints": goal}, "model_id": ids[LEFT], "execute": True}
            )
            reply = request(fleet.session, keys.planner_plan(LEFT), Trajectory, plan, timeout_s=60)
            assert (reply.stats or {}).get("executed"), reply.stats
            end = watch.wait(reply.points[-1].t, 30.0)
        assert end.outcome == "done", end
        with left_lock:
            assert left_states, "no joint state from the left cell's bus"
            np.testing.assert_allclose(left_states[-1], goal, atol=GOAL_TOLERANCE_RAD)
        with right_lock:
            assert len(right_states) > 10, "the right cell's bus stopped sending joint states"
            held = np.array(right_states)
        assert held.shape[1] == 3
        assert np.abs(held - held[0]).max() <= HOLD_RAD, np.abs(held - held[0]).max()
        assert "executing" not in right_statuses, right_statuses
        # an unplug on the left: a new model there; the right one stays ready on its own
        ack = fleet.unplug(2, robot=LEFT)
        new_left = fleet.wait_ready(timeout_s=240, model_id=ack.details["model_id"], robot=LEFT)
        assert new_left != ids[LEFT]
        assert fleet.wait_ready(timeout_s=30, robot=RIGHT) == ids[RIGHT]
        code, output = fleet.stop()
    assert code == 130, output
    for robot, _ in CELLS:
        assert f"[{robot}] model ready: " in output, output
    assert "[left] chain: module 2" in output, output
