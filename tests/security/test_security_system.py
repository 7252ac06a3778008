"""``moirs up --secure``: the whole system behind mTLS and the ACL (issue 14, item 3).

Each test is a row of issue 14's probe: without a certificate nobody connects; a viewer
cannot move the arm or unplug a module; spoofed ``model/info``, ``discovery/sequence``,
``bus/status`` and a raw CAN EMCY frame from an operator or viewer certificate are dropped;
the operator's trajectory moves the arm and its stop stops it (so "did not move" is
measured on an arm that can move).
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Iterator

import can
import numpy as np
import pytest
import zenoh

from common.canbus.objects import COB_EMCY
from common.fabric import keys
from common.fabric.certs import CertDir, make_certs
from common.fabric.messages import Trajectory
from common.fabric.service import command
from moirs.harness import UpProcess, get_bytes
from tests.conftest import wait_for

pytestmark = pytest.mark.slow
STILL_RAD = 1e-3


class Watch:
    """Joint positions and bus states of the live arm, and every sample under moirs/arm."""

    def __init__(self, session: zenoh.Session) -> None:
        self.positions: list[np.ndarray] = []
        self.states: list[str] = []
        self.payloads: list[bytes] = []
        self._lock = threading.Lock()
        self.session = session  # a session nobody holds is closed
        self.sub = session.declare_subscriber(keys.robot_all(), self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        key, data = str(sample.key_expr), bytes(sample.payload.to_bytes())
        with self._lock:
            self.payloads.append(data)
            if key == keys.bus_joint_states():
                self.positions.append(np.array(json.loads(data)["position"]))
            elif key == keys.bus_status():
                self.states.append(json.loads(data)["state"])

    def now(self) -> np.ndarray:
        with self._lock:
            return self.positions[-1].copy()

    def travel_since(self, start: np.ndarray, last: int = 100) -> float:
        with self._lock:
            return max(float(np.max(np.abs(p - start))) for p in self.positions[-last:])

    def saw(self, payload: bytes) -> bool:
        with self._lock:
            return any(payload in p for p in self.payloads)


@pytest.fixture(scope="module")
def system(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[UpProcess, dict]]:
    base = tmp_path_factory.mktemp("secure")
    certs = make_certs(base / "certs")
    only = ("sim", "discovery", "modelgen", "planner", "actuator-bus")
    with UpProcess(base / "logs", only=only, secure=certs.path) as up:
        # every service ready on the chain's model, through the ACL (status keys are each
        # service's own to put, everyone's to read)
        model_id = up.wait_ready(timeout_s=180)
        info = up.wait_info(lambda i: i.get("model_id") == model_id, timeout_s=30)
        assert info["dof"] == 3
        yield up, info


def _session(up: UpProcess, role: str) -> zenoh.Session:
    return zenoh.open(up.client_config(role))


def _plan(up: UpProcess, goal: list[float]) -> bytes:
    request = {"goal": {"joints": goal}, "execute": False, "options": {"seed": 3}}
    deadline, last = time.monotonic() + 40, "no reply"
    while time.monotonic() < deadline:
        for reply in up.session.get(keys.planner_plan(), payload=json.dumps(request), timeout=30):
            if reply.ok is not None:
                return bytes(reply.ok.payload.to_bytes())
            last = reply.err.payload.to_bytes().decode()
        time.sleep(0.5)
    pytest.fail(f"the planner gave the operator no trajectory: {last}")


def test_without_a_certificate_nobody_connects(system) -> None:  # type: ignore[no-untyped-def]
    up, _info = system
    with pytest.raises(zenoh.ZError):
        zenoh.open(up.client_config(role=None)).close()
        pytest.fail("a client without a certificate connected")
    assert CertDir(up.secure).check()  # type: ignore[arg-type]


def test_spoofed_state_and_can_frames_are_dropped(system) -> None:  # type: ignore[no-untyped-def]
    up, info = system
    watch = Watch(_session(up, "recorder"))
    wait_for(lambda: bool(watch.positions), timeout_s=30, what="joint states for the recorder")
    spoofs = {
        keys.model_info(): {"model_id": "spoof-model", "sequence": "H1", "dof": 1},
        keys.discovery_sequence(): {"sequence": "H1", "model_id": "spoof-seq", "modules": []},
        keys.bus_status(): {"state": "fault", "reason": "spoof-status", "model_id": ""},
        keys.sim_unplug(): {"position": 2},
    }
    sessions = [_session(up, "operator"), _session(up, "viewer")]
    try:
        for session in sessions:
            for key, message in spoofs.items():
                if key == keys.sim_unplug() and session is sessions[0]:
                    continue  # the operator may unplug: only the viewer's must be dropped
                session.put(key, json.dumps(message))
            bus = can.Bus(interface="zenoh", channel=keys.can(), zenoh_session=session)
            # an EMCY frame, "generic error", from node 1: faulted the bus in 5 ms unguarded
            bus.send(
                can.Message(
                    arbitration_id=COB_EMCY + 1,
                    data=bytes([0, 0x10, 1, 0, 0, 0, 0, 0]),
                    is_extended_id=False,
                )
            )
            bus.shutdown()
        time.sleep(1.5)  # a spoof that got through would have been seen and acted on by now
        for marker in (b"spoof-model", b"spoof-seq", b"spoof-status"):
            assert not watch.saw(marker), f"{marker!r} got through"
        now = json.loads(get_bytes(up.session, keys.model_info()) or b"{}")
        assert now.get("model_id") == info["model_id"] and now.get("dof") == 3
        status = json.loads(get_bytes(up.session, keys.bus_status()) or b"{}")
        assert status.get("state") == "idle", f"the bus reacted to a spoof: {status}"
        assert "fault" not in watch.states
    finally:
        for session in (*sessions, watch.session):
            session.close()


def test_a_viewer_cannot_move_the_arm_an_operator_can_and_stops_it(system) -> None:  # type: ignore[no-untyped-def]
    up, _info = system
    watch = Watch(up.session)
    wait_for(lambda: bool(watch.positions), timeout_s=30, what="joint states")
    start = watch.now()
    trajectory = _plan(up, [1.2, -0.9, 1.1])
    viewer = _session(up, "viewer")
    try:
        viewer.put(keys.bus_trajectory(), trajectory)
        time.sleep(1.5)
        assert watch.travel_since(start) < STILL_RAD, "a viewer's trajectory moved the arm"
        assert "executing" not in watch.states
    finally:
        viewer.close()

    # the operator's, the same trajectory, as the CLI sends it: a query, whose answer says
    # the bus took it (a put says nothing: under load it was lost or refused unseen)
    ack = command(up.session, keys.bus_trajectory(), Trajectory.from_json(trajectory), timeout_s=20)
    assert ack.accepted, ack.reason
    wait_for(lambda: watch.travel_since(start, 20) > 0.05, timeout_s=20, what="motion")
    up.session.put(keys.bus_stop(), json.dumps({"reason": "operator test"}))
    wait_for(
        lambda: "executing" in watch.states and watch.states[-1] == "idle",
        timeout_s=30,
        what="executing, then idle after the stop",
    )
    status = json.loads(get_bytes(up.session, keys.bus_status()) or b"{}")
    assert str(status.get("reason", "")).startswith("stopped"), status
    goal = np.array(json.loads(trajectory)["points"][-1]["q"])
    assert float(np.max(np.abs(watch.now() - goal))) > 0.05, "the stop came after the goal"


def test_the_planner_executes_its_own_plan_in_secure_mode(system) -> None:  # type: ignore[no-untyped-def]
    up, _info = system
    watch = Watch(up.session)
    goal = [0.3, -0.2, 0.4]
    request = {"goal": {"joints": goal}, "execute": True, "options": {"seed": 3}}
    deadline = time.monotonic() + 40
    while time.monotonic() < deadline:  # the bus may still be stopping from the last test
        replies = list(up.session.get(keys.planner_plan(), payload=json.dumps(request), timeout=30))
        if replies and replies[0].ok is not None:
            break
        time.sleep(0.5)
    else:
        pytest.fail("the planner would not plan and execute for the operator")
    wait_for(
        lambda: "executing" in watch.states and watch.states[-1] == "idle",
        timeout_s=30,
        what="the planner's trajectory put on bus/trajectory, executed",
    )
    # "idle" is the bus's setpoints done; the arm settles on the goal just after (the
    # simulated arm lags the setpoints when it was starved of CPU, as an arm does that slips)
    wait_for(
        lambda: float(np.max(np.abs(watch.now() - np.array(goal)))) < 0.01,
        timeout_s=5,
        what=f"the arm to settle on {goal}",
    )
