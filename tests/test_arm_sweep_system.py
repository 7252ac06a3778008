"""Every valid arm plugs in and moves (issue 12), through the processes of ``moirs up``.

For each arm, ``moirs up --sequence ARM`` powers the simulated chain up, and the arm goes
through discovery → modelgen → planner → bus with the simulator: the test waits for its
``model/info`` and for the bus to be ready with it, asks the planner for a goal near where
the arm is with ``execute: true`` (naming the model it expects), and checks that the
measured joints end there. The simulator must power the arm up where it can physically be:
the ``power_up_rad`` that ``model/info`` reports (the rest pose where q = 0 is not clear).
The in-process sweep over many more arms is ``tests/test_arm_sweep.py``; a module plugged
on a running arm is ``tests/test_clearance.py``.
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
from common.model.sequence import format_sequence, parse_sequence
from moirs.harness import UpProcess, get_bytes
from services.planner.collision import CollisionChecker
from services.planner.model import load_model
from tests.test_arm_sweep import nearby_goal

GOAL_TOLERANCE_RAD = 0.01
SAG_RAD = 0.05
_rng = np.random.default_rng(20261216)
ARMS = [
    "H4(port=30)-H1(pivot=-45)-H1(pivot=60)-L1(pivot=60)-L3(pivot=90,port=90)",  # 37 mm at 0
    "H1-H4(pivot=90)-L4(port=30)",  # inside the padding at 0
    format_sequence(random_sequence(_rng, (5, 6))),
    # 12 arms through every process (about 4 s each); 60 more in process (test_arm_sweep.py)
    *(format_sequence(random_sequence(_rng, (2, 6))) for _ in range(9)),
]


def _plan(up: UpProcess, request: dict[str, Any], text: str) -> dict[str, Any]:
    """The planner's reply; while it is still loading the new model, ask again."""
    deadline = time.monotonic() + 30
    while True:
        replies = list(up.session.get(keys.planner_plan(), payload=json.dumps(request), timeout=30))
        assert replies, f"{text}: no reply from the planner"
        if replies[0].ok is not None:
            return dict(json.loads(replies[0].ok.payload.to_bytes()))
        assert replies[0].err is not None
        error = json.loads(replies[0].err.payload.to_bytes())["error"]
        assert error["kind"] in ("no_model", "stale_model") and time.monotonic() < deadline, (
            text,
            error,
        )
        time.sleep(0.2)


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

        def on_status(sample) -> None:  # type: ignore[no-untyped-def]
            with lock:
                latest["status"] = json.loads(sample.payload.to_bytes())

        up.session.declare_subscriber(keys.bus_joint_states(), on_state)
        up.session.declare_subscriber(keys.bus_status(), on_status)
        info = up.wait_info(lambda i: i.get("sequence") == text, timeout_s=120)
        deadline = time.monotonic() + 60
        status: dict[str, Any] = {}
        while time.monotonic() < deadline:
            status = json.loads(get_bytes(up.session, keys.bus_status()) or b"{}")
            with lock:
                q = latest.get("q")
            if (
                status.get("state") == "idle"
                and status.get("model_id") == info["model_id"]
                and str(status.get("reason", "")).startswith("ready")
                and isinstance(q, np.ndarray)
                and len(q) == info["dof"]
            ):
                break
            time.sleep(0.1)
        else:
            pytest.fail(f"{text}: the bus never became ready: {status}")
        time.sleep(0.3)  # a few more joint states, so that q is where the arm rests
        with lock:
            start = np.array(latest["q"])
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
                state = dict(latest.get("status") or {})
            if state.get("state") == "idle" and np.abs(q - goal).max() < GOAL_TOLERANCE_RAD:
                break
            time.sleep(0.05)
        else:
            pytest.fail(f"{text}: did not reach {goal.tolist()}: at {q.tolist()}, {state}")
