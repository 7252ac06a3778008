"""Every valid arm plugs in and moves (issue 12), through the processes of ``moirs up``.

For each arm, ``moirs up --sequence ARM`` powers the simulated chain up, and the arm goes
through discovery → modelgen → planner → bus with the simulator: the test waits for its
``model/info`` and for the bus to be ready with it, asks the planner for a goal near where
the arm is with ``execute: true`` (naming the model it expects), and checks that the
measured joints end there. The simulator must power the arm up where it can physically be:
the ``power_up_rad`` that ``model/info`` reports (the rest pose where q = 0 is not clear).
The in-process sweep over many more arms is ``tests/model/test_arm_sweep.py``; a module plugged
on a running arm is ``tests/model/test_clearance.py``.
"""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from common.fabric import keys
from common.model.assembly import random_sequence
from common.model.model import build_complete_model
from common.model.sequence import format_sequence, model_id, parse_sequence
from moirs.harness import UpProcess, get_bytes
from services.planner.collision import CollisionChecker
from services.planner.model import load_model
from tests.model.test_arm_sweep import nearby_goal

GOAL_TOLERANCE_RAD = 0.01
SAG_RAD = 0.05
_rng = np.random.default_rng(20261216)
ARMS = [
    "H4(port=30)-H1(pivot=-45)-H1(pivot=60)-L1(pivot=60)-L3(pivot=90,port=90)",  # 37 mm at 0
    "H1-H4(pivot=90)-L4(port=30)",  # inside the padding at 0
    format_sequence(random_sequence(_rng, (5, 6))),
    # 6 arms through every process (4 s each on a quiet machine, 10 s in CI); 60 more in
    # process (test_arm_sweep.py). It was 12: CI's 20 minutes are shared with everything else
    *(format_sequence(random_sequence(_rng, (2, 6))) for _ in range(3)),
]


def _plan(up: UpProcess, request: dict[str, Any], text: str) -> dict[str, Any]:
    """The planner's reply, once every service is ready on the model: no retries needed."""
    replies = list(up.session.get(keys.planner_plan(), payload=json.dumps(request), timeout=60))
    assert replies, f"{text}: no reply from the planner"
    assert replies[0].ok is not None, (text, replies[0].err.payload.to_bytes())  # type: ignore[union-attr]
    return dict(json.loads(replies[0].ok.payload.to_bytes()))


def _states_after(latest: dict[str, Any], lock: threading.Lock, count: int) -> None:
    """Wait for ``count`` more joint states: the arm has settled on its drives by then."""
    with lock:
        start = latest.get("n", 0)
    deadline = time.monotonic() + 60
    while True:
        with lock:
            if latest.get("n", 0) >= start + count:
                return
        assert time.monotonic() < deadline, "the bus stopped sending joint states"
        time.sleep(0.01)


@pytest.mark.slow
@pytest.mark.parametrize("text", ARMS)
def test_an_arm_powers_up_where_it_can_be_and_moves_to_a_nearby_goal(
    tmp_path: Path, text: str
) -> None:
    with UpProcess(tmp_path, extra=["--sequence", text]) as up:
        lock = threading.Lock()
        latest: dict[str, Any] = {}

        def on_state(sample) -> None:  # type: ignore[no-untyped-def]
            with lock:
                latest["q"] = np.array(json.loads(sample.payload.to_bytes())["position"])
                latest["n"] = latest.get("n", 0) + 1

        up.session.declare_subscriber(keys.bus_joint_states(), on_state)
        expected = model_id(parse_sequence(text))
        # Every service ready on this arm's model, as each says on its status key: the bus has
        # its drives up, the planner its model (a busy machine may take minutes: a bound, not
        # a sleep).
        up.wait_ready(timeout_s=240, model_id=expected)
        info = json.loads(get_bytes(up.session, keys.model_info()) or b"{}")
        assert info.get("model_id") == expected, info
        _states_after(latest, lock, 20)
        with lock:
            start = np.array(latest["q"])
        assert len(start) == info["dof"]
        # Powered up where it can physically be: q = 0 if clear, else the rest pose. (A
        # heavy arm sags a little on its brakes before the drives hold it: SAG_RAD.)
        power_up = np.array(info["clearance"]["power_up_rad"])
        np.testing.assert_allclose(start, power_up, atol=SAG_RAD)
        if info["clearance"]["state"] != "clear":
            assert np.abs(power_up).max() > 4 * SAG_RAD
        model = build_complete_model(parse_sequence(text))
        assert model.model_id == info["model_id"]
        pm = load_model(model.urdf, model.model_id, model.srdf, model.limits_yaml)
        goal = nearby_goal(pm, CollisionChecker(pm), start)
        request = {
            "goal": {"joints": goal.tolist()},
            "model_id": info["model_id"],  # a planner still on an older model says so
            "execute": True,
            "options": {"seed": 3},
        }
        trajectory = _plan(up, request, text)
        stats = trajectory.get("stats") or {}
        assert stats.get("executed", True), (text, stats.get("bus"))
        deadline = time.monotonic() + trajectory["points"][-1]["t"] + 30
        while time.monotonic() < deadline:
            with lock:
                q = np.array(latest["q"])
            # asked, not only heard: a sample may be late on a busy machine, a query answers
            state = json.loads(get_bytes(up.session, keys.bus_status()) or b"{}")
            if state.get("state") == "idle" and np.abs(q - goal).max() < GOAL_TOLERANCE_RAD:
                break
            time.sleep(0.05)
        else:
            pytest.fail(f"{text}: did not reach {goal.tolist()}: at {q.tolist()}, {state}")
