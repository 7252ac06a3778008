"""``moirs replay`` into a live system does not move the arm (issue 14, item 2).

A recording holds state, a planned trajectory for the live model, ``sim/unplug`` and the
bus's liveliness token, all of robot ``arm``. Replayed by default, onto the robot name of
the live arm with ``--commands``, and with ``--commands`` under ``replay``, the arm stays
put and keeps its three modules; the control at the end, ``--i-know``, shows that the same
recording does move it, so "did not move" is measured, not assumed.
"""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from common.fabric import keys
from common.fabric.messages import JSON_ENCODING
from moirs.harness import UpProcess, get_bytes
from services.recorder.mcap_log import KIND_PUT, McapLog
from services.recorder.replay import COMMAND, OTHER, STATE, key_class
from tests.conftest import run_moirs, wait_for

pytestmark = pytest.mark.slow
#: the held arm sags a little under gravity on a busy machine (5 mrad seen with both cores
#: busy); the replayed plan would move it 0.4 rad and more
STILL_RAD = 0.02


def test_key_classes() -> None:
    state = [
        keys.bus_joint_states(),
        keys.bus_status(),
        keys.discovery_sequence(),
        keys.model_info(),
        keys.model_urdf(),
        keys.scene(),
        keys.module_token("arm", 2),
    ]
    command = [
        keys.bus_trajectory(),
        keys.bus_stop(),
        keys.sim_plug(),
        keys.sim_unplug(),
        keys.planner_plan(),
        keys.can(),
    ]
    assert {key_class(k) for k in state} == {STATE}
    assert {key_class(k) for k in command} == {COMMAND}
    assert key_class(keys.alive("arm", "actuator_bus")) == OTHER
    assert key_class("moirs/arm/custom/thing") == OTHER
    assert key_class("elsewhere/x") == OTHER


class Arm:
    """The live arm's joint positions, and everything seen under ``moirs/replay/**``."""

    def __init__(self, up: UpProcess) -> None:
        self.positions: list[np.ndarray] = []
        self.replayed: list[str] = []
        #: every state the live bus has said (bus/status), in order
        self.bus_states: list[str] = []
        self._lock = threading.Lock()
        up.session.declare_subscriber(keys.bus_joint_states(), self._on_state)
        up.session.declare_subscriber(keys.bus_status(), self._on_bus_status)
        up.session.declare_subscriber(keys.robot_all("replay"), self._on_replay)

    def _on_state(self, sample) -> None:  # type: ignore[no-untyped-def]
        with self._lock:
            self.positions.append(np.array(json.loads(sample.payload.to_bytes())["position"]))

    def _on_bus_status(self, sample) -> None:  # type: ignore[no-untyped-def]
        with self._lock:
            self.bus_states.append(json.loads(sample.payload.to_bytes())["state"])

    def _on_replay(self, sample) -> None:  # type: ignore[no-untyped-def]
        with self._lock:
            self.replayed.append(str(sample.key_expr))

    def now(self) -> np.ndarray:
        with self._lock:
            return self.positions[-1].copy()

    def travel_since(self, start: np.ndarray) -> float:
        with self._lock:
            return max(float(np.max(np.abs(p - start))) for p in self.positions[-200:])


def _wait_ready(up: UpProcess, model_id: str) -> None:
    def ready() -> bool:
        status = json.loads(get_bytes(up.session, keys.bus_status()) or b"{}")
        return status.get("state") == "idle" and status.get("model_id") == model_id

    wait_for(ready, timeout_s=40, what="the bus ready and idle")


def _plan(up: UpProcess, request: dict[str, object]) -> bytes:
    """A trajectory for the live model (the planner may still be loading it: retry)."""
    deadline, last = time.monotonic() + 40, "no reply"
    while time.monotonic() < deadline:
        for reply in up.session.get(keys.planner_plan(), payload=json.dumps(request), timeout=30):
            if reply.ok is not None:
                return bytes(reply.ok.payload.to_bytes())
            last = reply.err.payload.to_bytes().decode()
        time.sleep(0.5)
    pytest.fail(f"the planner gave no trajectory: {last}")


def _recording(path: Path, up: UpProcess, trajectory: bytes) -> None:
    """A recording of robot ``arm`` with state, commands and the bus's token."""
    info = get_bytes(up.session, keys.model_info())
    sequence = get_bytes(up.session, keys.discovery_sequence())
    assert info is not None and sequence is not None
    t0 = time.time_ns()
    with McapLog(str(path)) as log:
        log.write_liveliness(keys.alive("arm", "actuator_bus"), True, t0)
        for i, (key, data) in enumerate(
            [
                (keys.discovery_sequence(), sequence),
                (keys.model_info(), info),
                (keys.bus_status(), b'{"state":"idle","reason":"ready","model_id":""}'),
                (keys.bus_trajectory(), trajectory),
                (keys.sim_unplug(), b'{"position": 2}'),
            ]
        ):
            channel = log.register_channel(key, JSON_ENCODING, KIND_PUT)
            log.write(channel, data, t0 + i * 1000, t0 + i * 1000)


def test_a_replay_does_not_move_the_live_arm(tmp_path: Path, subprocess_env) -> None:  # type: ignore[no-untyped-def]
    with UpProcess(
        tmp_path, only=("sim", "discovery", "modelgen", "planner", "actuator-bus")
    ) as up:
        info = up.wait_info(lambda i: i.get("dof") == 3)
        _wait_ready(up, info["model_id"])
        arm = Arm(up)
        request = {"goal": {"joints": [0.5, -0.4, 0.8]}, "execute": False, "options": {"seed": 3}}
        trajectory = _plan(up, request)
        recording = tmp_path / "rec.mcap"
        _recording(recording, up, trajectory)
        wait_for(lambda: bool(arm.positions), timeout_s=30, what="joint states")
        start, said = arm.now(), len(arm.bus_states)
        connect = ["--connect", up.endpoint]

        def replay(*flags: str):  # type: ignore[no-untyped-def]
            return run_moirs(
                "replay", str(recording), "--fast", *connect, *flags, env=subprocess_env
            )

        out = replay()  # the default: state only, as robot "replay"
        assert out.returncode == 0, out.stderr
        wait_for(lambda: len(arm.replayed) >= 3, 20, "the replayed state under moirs/replay")
        state = {keys.discovery_sequence("replay"), keys.model_info("replay")}
        assert set(arm.replayed) == state | {keys.bus_status("replay")}, "state keys only"

        out = replay("--commands", "--as", "arm")
        assert out.returncode == 2 and "live actuator bus" in out.stderr, out.stderr

        out = replay("--commands")  # commands, but onto robot "replay", where no bus lives
        assert out.returncode == 0, out.stderr
        wait_for(lambda: keys.bus_trajectory("replay") in arm.replayed, 20, "the replayed plan")
        assert keys.sim_unplug("replay") in arm.replayed

        # An observation window, not a wait for a race: a trajectory that got through would
        # have the live bus executing (or refusing it, which is a status too) by now.
        time.sleep(1.5)
        assert "executing" not in arm.bus_states[said:], arm.bus_states
        assert arm.travel_since(start) < STILL_RAD, "the live arm moved during a replay"
        now = json.loads(get_bytes(up.session, keys.model_info()) or b"{}")
        assert now.get("model_id") == info["model_id"], "the replayed unplug reached the sim"

        # the control: the same recording, forced onto the live arm, does move it
        out = replay("--commands", "--as", "arm", "--i-know", "--topics", "*/bus/trajectory")
        assert out.returncode == 0, out.stderr
        wait_for(lambda: arm.travel_since(start) > 0.1, timeout_s=20, what="the forced replay")
