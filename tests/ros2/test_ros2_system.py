"""``moirs up --ros2`` as processes, against zenoh-ros2-sdk: the simulated arm moves."""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import zenoh
from zenoh_ros2_sdk import ROS2Publisher, ROS2Subscriber

from common.fabric import keys
from services.ros2_bridge import interfaces
from tests.conftest import wait_for
from tests.ros2.test_ros2_bridge import (
    JOINTS,
    LATCHED,
    SEQUENCE,
    Collector,
    _cosine,
    _ros_trajectory,
    sdk_session,
    use_shipped_definitions,
    wait_matched,
)


def _bus_ready(session: zenoh.Session) -> bool:
    for reply in session.get(keys.bus_status(), timeout=1.0):
        if reply.ok is not None:
            return str(json.loads(reply.ok.payload.to_bytes()).get("reason", "")).startswith(
                "ready"
            )
    return False


def wait_until(
    predicate: Callable[[], bool], timeout_s: float, describe: Callable[[], str]
) -> None:
    """Poll ``predicate``; on time-out fail with ``describe()`` as it is then, not before."""
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            pytest.fail(f"timed out after {timeout_s} s waiting for {describe()}")
        time.sleep(0.02)


@pytest.mark.slow
def test_moirs_up_ros2_the_simulated_arm_executes_an_sdk_joint_trajectory(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from moirs.harness import UpProcess

    only = ("sim", "discovery", "modelgen", "actuator-bus")
    with UpProcess(tmp_path, only=only, extra=["--ros2"]) as up:
        up.wait_info(lambda i: i.get("dof") == 3)
        use_shipped_definitions(monkeypatch)
        sdk = sdk_session(up.endpoint)
        try:
            description, states, statuses = Collector(), Collector(), Collector()
            subs = [
                ROS2Subscriber("/robot_description", interfaces.STRING, description, qos=LATCHED),
                ROS2Subscriber("/joint_states", interfaces.JOINT_STATE, states),
                ROS2Subscriber("/moirs/status", interfaces.STRING, statuses, qos=LATCHED),
            ]
            wait_for(lambda: bool(description.items), 60, "/robot_description from moirs up --ros2")
            assert f"<!-- moirs: {SEQUENCE} -->" in description.items[0].data
            # Ready may have come before our subscription, and zenoh-ros2-sdk cannot fetch the
            # history of a topic with a '/' inside its name (it does not mangle it in its
            # liveliness query), so ask the bus on its moirs key.
            wait_until(lambda: _bus_ready(up.session), 60, lambda: "the bus to be ready")
            start = np.array(states.wait(1, what="/joint_states")[-1].position)
            goal = start + np.array([0.3, -0.2, 0.25])
            publisher = ROS2Publisher("/moirs/joint_trajectory", interfaces.JOINT_TRAJECTORY)
            wait_matched(publisher, "moirs up's bridge subscribed to /moirs/joint_trajectory", 30)
            # Too fast for the joints' velocity limits: the bus refuses it, as it would on
            # bus/trajectory, and says so on /moirs/status.
            _ros_trajectory(publisher, list(JOINTS), _cosine(start, goal, 0.2))

            def said() -> str:
                return f"/moirs/status said {[m.data for m in statuses.items]}"

            wait_until(
                lambda: any(
                    "refused" in json.loads(m.data).get("reason", "") for m in statuses.items
                ),
                30,
                lambda: f"a refusal on /moirs/status; {said()}",
            )
            _ros_trajectory(publisher, list(JOINTS), _cosine(start, goal, 3.0))

            def arrived() -> bool:
                with states.lock:
                    last = np.array(states.items[-1].position)
                done = [json.loads(m.data)["state"] for m in statuses.items]
                return (
                    "executing" in done
                    and done[-1] == "idle"
                    and bool(np.all(abs(last - goal) < 0.01))
                )

            wait_until(
                arrived,
                60,
                lambda: (
                    f"the arm to reach {goal} from {start}; {said()}, last {states.items[-1].position}"
                ),
            )
            publisher.close()
            for sub in subs:
                sub.close()
        finally:
            sdk.close()


def test_moirs_up_starts_the_bridges_only_when_asked() -> None:
    import argparse

    from moirs.cli import COMMANDS
    from moirs.commands import up

    parser = argparse.ArgumentParser()
    up.add_arguments(parser)
    installed = set(COMMANDS)

    def started(*argv: str) -> dict[str, list[str]]:
        args = parser.parse_args(["--no-record", *argv])
        return {c.name: c.argv for c in up._children(args, "tcp/127.0.0.1:7447", installed)}

    plain = started()
    assert "ros2" not in plain and "foxglove" not in plain
    both = started("--ros2", "--foxglove")
    assert both["ros2"][-5:] == ["ros2", "--robot", "arm", "--connect", "tcp/127.0.0.1:7447"]
    assert both["foxglove"][-5:] == [
        "foxglove",
        "--robot",
        "arm",
        "--connect",
        "tcp/127.0.0.1:7447",
    ]
