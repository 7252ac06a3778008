"""End to end with motion: ``moirs up``, plan with ``execute``, wait for ``idle``.

A plain Zenoh client asks the planner for a goal with ``execute: true``, then watches
``bus/status`` go executing → idle and ``bus/joint_states`` follow the planned path.
The bounds are docs/actuator-bus.md's: the arm ends within 0.01 rad of the goal on every
joint, and no joint state strays more than 0.05 rad (per joint) from the planned path.
"""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import numpy as np

from common.fabric import keys
from moirs.harness import UpProcess
from tests.conftest import wait_for

GOAL_TOLERANCE_RAD = 0.01
PATH_TOLERANCE_RAD = 0.05


def test_plan_execute_reaches_the_goal_and_tracks_the_path(tmp_path: Path) -> None:
    with UpProcess(tmp_path) as up:
        info = up.wait_info(lambda i: i.get("dof") == 3)
        states: list[np.ndarray] = []
        statuses: list[str] = []
        reasons: list[str] = []
        lock = threading.Lock()

        def on_state(sample) -> None:  # type: ignore[no-untyped-def]
            with lock:
                states.append(np.array(json.loads(sample.payload.to_bytes())["position"]))

        def on_status(sample) -> None:  # type: ignore[no-untyped-def]
            status = json.loads(sample.payload.to_bytes())
            with lock:
                statuses.append(status["state"])
                reasons.append(f"{status['state']}: {status.get('reason', '')}")

        up.session.declare_subscriber(keys.bus_joint_states(), on_state)
        up.session.declare_subscriber(keys.bus_status(), on_status)
        # Every service says on its status key when it is ready on this model: the bus once its
        # drives are up (a trajectory before that is refused, as it should be), the planner
        # once its model is loaded.
        assert up.wait_ready(model_id=info["model_id"], timeout_s=180) == info["model_id"]
        wait_for(lambda: bool(states), timeout_s=30, what="joint states from the actuator bus")

        goal = [0.5, -0.4, 0.8]
        request = {"goal": {"joints": goal}, "execute": True, "options": {"seed": 3}}
        replies = list(up.session.get(keys.planner_plan(), payload=json.dumps(request), timeout=30))
        assert replies and replies[0].ok is not None, (
            replies[0].err.payload.to_bytes() if replies else "no reply"
        )
        trajectory = json.loads(replies[0].ok.payload.to_bytes())
        assert trajectory["model_id"] == info["model_id"]
        planned = np.array([p["q"] for p in trajectory["points"]])
        np.testing.assert_allclose(planned[-1], goal, atol=1e-6)

        deadline = time.monotonic() + trajectory["points"][-1]["t"] + 60  # a bound, not a wait
        while time.monotonic() < deadline:
            with lock:
                if "executing" in statuses and statuses[-1] == "idle":
                    break
            time.sleep(0.05)
        with lock:
            assert "executing" in statuses and statuses[-1] == "idle", reasons
            start = len(states) - 1
            seen = list(states)
        # a few more joint states at rest (counted, not slept for)
        wait_for(lambda: len(states) >= start + 21, timeout_s=30, what="joint states at rest")
        with lock:
            final = states[-1]
        np.testing.assert_allclose(final, goal, atol=GOAL_TOLERANCE_RAD)
        # Distance, per joint, from each measured state to the nearest planned sample.
        moving = np.array(seen[: start + 1])
        gaps = np.abs(moving[:, None, :] - planned[None, :, :]).max(axis=2).min(axis=1)
        assert gaps.max() <= PATH_TOLERANCE_RAD, f"strayed {gaps.max():.4f} rad from the path"
