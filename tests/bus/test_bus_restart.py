"""SIGKILL of the actuator bus mid-move (issue 11): the restarted bus says first that it aborted.

``moirs up`` as a subprocess; a long motion is planned and executed; the actuator-bus process
is killed with SIGKILL while executing. The supervisor restarts it, and its first status is
``aborted: restarted during a trajectory (...)``, then it is ready again; the arm held.
"""

from __future__ import annotations

import json
import os
import signal
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from common.fabric import keys
from moirs.harness import UpProcess, get_bytes


def _bus_pid(up: UpProcess) -> int | None:
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            argv = (entry / "cmdline").read_bytes().split(b"\0")
            stat = (entry / "stat").read_text().split()
        except OSError:
            continue
        mine = b"actuator-bus" in argv and up.endpoint.encode() in b" ".join(argv)
        if mine and "Z" not in stat[2]:
            return int(entry.name)
    return None


@pytest.mark.slow
def test_sigkill_mid_move_then_the_new_bus_says_it_aborted(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("XDG_RUNTIME_DIR", str(tmp_path))  # the marker's home, this test's own
    with UpProcess(tmp_path) as up:
        info = up.wait_info(lambda i: i.get("dof") == 3)
        statuses: list[dict] = []
        states: list[list[float]] = []
        lock = threading.Lock()

        def on_status(sample) -> None:  # type: ignore[no-untyped-def]
            with lock:
                statuses.append(json.loads(sample.payload.to_bytes()))

        def on_state(sample) -> None:  # type: ignore[no-untyped-def]
            with lock:
                states.append(json.loads(sample.payload.to_bytes())["position"])

        up.session.declare_subscriber(keys.bus_status(), on_status)
        up.session.declare_subscriber(keys.bus_joint_states(), on_state)
        deadline = time.monotonic() + 30
        while not str(
            json.loads(get_bytes(up.session, keys.bus_status()) or b"{}").get("reason", "")
        ).startswith("ready"):
            assert time.monotonic() < deadline, "the bus never became ready"
            time.sleep(0.05)
        request = {"goal": {"joints": [2.5, -0.4, 0.8]}, "execute": True}
        deadline = time.monotonic() + 30
        while True:  # the planner may still be coming up, or loading the model
            replies = list(
                up.session.get(keys.planner_plan(), payload=json.dumps(request), timeout=30)
            )
            if replies and replies[0].ok is not None:
                break
            why = replies[0].err.payload.to_bytes() if replies else b"no planner answered"
            assert time.monotonic() < deadline, why
            time.sleep(0.2)
        reply = json.loads(replies[0].ok.payload.to_bytes())
        assert reply["stats"]["executed"] is True, reply["stats"]
        assert reply["model_id"] == info["model_id"]
        pid = _bus_pid(up)
        assert pid is not None
        # kill it mid-move (the motion takes over 2 s; the reply came once it started)
        deadline = time.monotonic() + 2.0
        while True:
            with lock:
                last = statuses[-1]
            if last["state"] == "executing" or time.monotonic() > deadline:
                break
            time.sleep(0.01)
        assert last["state"] == "executing", statuses[-3:]
        os.kill(pid, signal.SIGKILL)
        with lock:
            killed_at = len(statuses)
        deadline = time.monotonic() + 40
        while True:
            with lock:
                after = statuses[killed_at:]
            if any(s["reason"].startswith("ready") for s in after):
                break
            assert time.monotonic() < deadline, f"not ready again: {after}"
            time.sleep(0.1)
        log = (tmp_path / "actuator-bus.log").read_text(errors="replace")[-3000:]
        assert after[0]["state"] == "fault", (after, log)
        assert after[0]["reason"].startswith("aborted: restarted during a trajectory"), after
        # meanwhile the drives held: the arm did not run on to the goal
        with lock:
            last = np.array(states[-1])
        assert np.abs(last - np.array([2.5, -0.4, 0.8])).max() > 0.1
