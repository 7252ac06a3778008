"""The live viewer over a real in-process Zenoh router: it follows the model, bus and plans."""

from __future__ import annotations

import json
import logging
import re
import signal
import subprocess
import threading
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import pytest
import zenoh

from common.fabric import keys
from common.fabric.messages import ModelInfo, Scene, Status, Trajectory
from common.fabric.service import Service, put
from common.model.sequence import model_id, parse_sequence
from common.model.urdf import sequence_to_urdf
from tests.conftest import MOIRS, wait_for
from viewer.live import LiveView
from viewer.model import ArmModel, tool_trace
from viewer.scene import start_server

ROBOT = "viewtest"


def _urdf(text: str) -> str:
    return sequence_to_urdf(parse_sequence(text))


@pytest.fixture
def live(zenoh_session: Callable[[], zenoh.Session]) -> Iterator[tuple[LiveView, zenoh.Session]]:
    viewer_session = zenoh_session()
    server = start_server(0)
    with Service(viewer_session, ROBOT, "viewer", handle_signals=False) as service:
        view = LiveView(service, server, plan_timeout_s=3.0)
        try:
            yield view, zenoh_session()
        finally:
            view.close()
            server.stop()


def _put_json(session: zenoh.Session, key: str, obj: dict[str, Any]) -> None:
    session.put(key, json.dumps(obj), encoding=zenoh.Encoding("application/json"))


def test_view_follows_plug_and_unplug(live: tuple[LiveView, zenoh.Session]) -> None:
    view, session = live
    key = keys.model_urdf(ROBOT)
    session.put(key, _urdf("H1-L1"), encoding=zenoh.Encoding("application/xml"))
    wait_for(lambda: len(view.panel.sliders) == 2, what="2-joint arm")
    assert "j2_casing_out" in view.scene.shown_links
    assert "j3_casing_out" not in view.scene.shown_links
    assert [s.label for s in view.panel.sliders] == ["joint_1", "joint_2"]

    # Info of the two-joint chain, then a plug: the old info must not be shown for the new arm.
    put(
        session,
        keys.model_info(ROBOT),
        ModelInfo("mod2-old", 2, ("joint_1", "joint_2"), sequence="H1-L1"),
    )
    wait_for(lambda: "mod2-old" in view.panel.summary, what="model id of the 2-joint arm")

    # A plug: modelgen puts the URDF of the longer chain; the scene now has its links.
    session.put(key, _urdf("H1-H4-L4"), encoding=zenoh.Encoding("application/xml"))
    wait_for(lambda: "H1-H4-L4" in view.panel.summary, what="plugged arm in the panel")
    assert view.scene.arm is not None and view.scene.arm.dof == 3
    assert {"j3_casing_out", "j3_link", "j2_link"} <= set(view.scene.shown_links)
    assert len(view.panel.sliders) == 3
    assert "mod2-old" not in view.panel.summary

    # A URDF that cannot be read is rejected; the arm shown stays.
    rejected = view.service.rejected
    session.put(key, "<robot name='broken'><link name='a'/><joint name='j'/></robot>")
    wait_for(lambda: view.service.rejected == rejected + 1, what="bad URDF rejected")
    assert view.scene.arm is not None and view.scene.arm.dof == 3

    # An unplug back to two joints drops the third joint's links again.
    session.put(key, _urdf("H1-L1"), encoding=zenoh.Encoding("application/xml"))
    wait_for(lambda: len(view.panel.sliders) == 2, what="unplugged arm")
    assert not any(link.startswith("j3_") for link in view.scene.shown_links)


def test_joint_states_status_info_and_scene_are_shown(live: tuple[LiveView, zenoh.Session]) -> None:
    view, session = live
    seq = parse_sequence("H1-H4-L4")
    session.put(keys.model_urdf(ROBOT), sequence_to_urdf(seq))
    wait_for(lambda: view.scene.arm is not None, what="model")

    # Names in another order than the model's: the viewer maps them by name.
    _put_json(
        session,
        keys.bus_joint_states(ROBOT),
        {
            "stamp_ns": 1,
            "name": ["joint_3", "joint_1", "joint_2"],
            "position": [0.3, 0.1, 0.2],
            "velocity": [],
            "effort": [],
        },
    )
    wait_for(lambda: np.allclose(view.scene.q_rad, [0.1, 0.2, 0.3]), what="joint motion")

    put(session, keys.bus_status(ROBOT), Status("executing", "trajectory 1", model_id(seq)))
    wait_for(lambda: "executing: trajectory 1" in view.panel.summary, what="bus status")

    margin = {
        "joint": "joint_2",
        "kind": "H",
        "worst_torque_nm": 7.5,
        "nominal_nm": 12.0,
        "peak_nm": 30.5,
        "margin_nominal": 0.375,
        "margin_peak": 0.754,
    }
    info = ModelInfo.from_dict(
        {
            "model_id": model_id(seq),
            "dof": 3,
            "joint_names": ["joint_1", "joint_2", "joint_3"],
            # A record per joint as issue 3's info has, a bare number, one over nominal.
            "static_torque_margins": [
                0.25,
                margin,
                {**margin, "joint": "joint_3", "margin_nominal": -0.2},
            ],
            "torque_check": {"ok_nominal": False, "ok_peak": True, "poses": 10},
        }
    )
    put(session, keys.model_info(ROBOT), info)
    wait_for(lambda: "| joint_2 | 7.50 | 38% | 75% |" in view.panel.margins, what="margins")
    assert "| joint_1 | 0.25 |" in view.panel.margins
    assert "| joint_3 | 7.50 | -20% ⚠ | 75% |" in view.panel.margins
    assert "worst pose over nominal" in view.panel.margins
    assert model_id(seq) in view.panel.summary

    scene = Scene.from_dict(
        {
            "obstacles": [
                {
                    "name": "table",
                    "shape": "box",
                    "pose": {"position": [0.4, 0, -0.05]},
                    "size": [0.6, 0.6, 0.1],
                },
                {
                    "name": "post",
                    "shape": "cylinder",
                    "pose": {
                        "position": [0.3, 0.3, 0.2],
                        "orientation": [0, 0, 0.7071068, 0.7071068],
                    },
                    "radius": 0.03,
                    "length": 0.4,
                },
            ]
        }
    )
    put(session, keys.scene(ROBOT), scene)
    wait_for(lambda: view.scene.obstacle_names == ("table", "post"), what="obstacles")

    # Joint states of another chain (just after a plug) are skipped, not counted as bad.
    rejected = view.service.rejected
    _put_json(
        session,
        keys.bus_joint_states(ROBOT),
        {
            "stamp_ns": 2,
            "name": ["joint_1", "joint_2"],
            "position": [1.0, 1.0],
            "velocity": [],
            "effort": [],
        },
    )
    # A bad payload is counted and dropped; the viewer goes on.
    session.put(keys.bus_joint_states(ROBOT), b'{"stamp_ns": "soon"}')
    wait_for(lambda: view.service.rejected == rejected + 1, what="rejection")
    _put_json(
        session,
        keys.bus_joint_states(ROBOT),
        {
            "stamp_ns": 2,
            "name": ["joint_1", "joint_2", "joint_3"],
            "position": [0.0, -0.4, 0.0],
            "velocity": [],
            "effort": [],
        },
    )
    wait_for(lambda: np.allclose(view.scene.q_rad, [0.0, -0.4, 0.0]), what="motion after junk")
    assert view.service.rejected == rejected + 1


def _trajectory(arm: ArmModel, mid: str, goal: list[float]) -> Trajectory:
    points = [
        {
            "t": 0.5 * i,
            "q": list(np.asarray(goal) * i / 4),
            "v": [0.0] * arm.dof,
            "a": [0.0] * arm.dof,
        }
        for i in range(5)
    ]
    return Trajectory.from_dict(
        {"model_id": mid, "joint_names": list(arm.joint_names), "points": points}
    )


def test_trajectory_is_drawn_as_the_tool_trace(live: tuple[LiveView, zenoh.Session]) -> None:
    view, session = live
    seq = parse_sequence("H1-H4-L4")
    session.put(keys.model_urdf(ROBOT), sequence_to_urdf(seq))
    put(
        session,
        keys.model_info(ROBOT),
        ModelInfo(model_id(seq), 3, ("joint_1", "joint_2", "joint_3")),
    )
    wait_for(
        lambda: "model: mod3_arm" in view.panel.message and view.model_id == model_id(seq),
        what="model",
    )
    arm = view.scene.arm
    assert arm is not None

    put(session, keys.bus_trajectory(ROBOT), _trajectory(arm, "mod3-otherarm000", [1.0, 0.5, 0.2]))
    wait_for(lambda: "not drawn" in view.panel.message, what="stale trajectory note")
    assert view.scene.trace_m is None

    put(session, keys.bus_trajectory(ROBOT), _trajectory(arm, model_id(seq), [1.0, 0.5, 0.2]))
    wait_for(lambda: view.scene.trace_m is not None, what="tool trace")
    trace = view.scene.trace_m
    assert trace is not None and trace.shape == (5, 3)
    assert np.allclose(trace[-1], tool_trace(arm, [[1.0, 0.5, 0.2]])[0])
    assert np.linalg.norm(trace[-1] - trace[0]) > 0.05


def test_plan_button_asks_the_planner_with_the_slider_goal(
    live: tuple[LiveView, zenoh.Session],
) -> None:
    view, session = live
    seq = parse_sequence("H1-L1")
    session.put(keys.model_urdf(ROBOT), sequence_to_urdf(seq))
    wait_for(lambda: "model: mod2_arm" in view.panel.message, what="model")
    arm = view.scene.arm
    assert arm is not None
    requests: list[dict[str, Any]] = []

    def planner(query: zenoh.Query) -> None:
        assert query.payload is not None
        request = json.loads(query.payload.to_bytes())
        requests.append(request)
        if request["goal"]["joints"][0] > 1.0:
            query.reply_err(json.dumps({"error": {"kind": "unreachable", "message": "too far"}}))
            return
        reply = _trajectory(arm, model_id(seq), request["goal"]["joints"])
        query.reply(query.key_expr, reply.to_json())

    queryable = session.declare_queryable(keys.planner_plan(ROBOT), planner)
    try:
        view.panel.sliders[0].value = 45.0
        view.panel.sliders[1].value = -30.0
        trajectory = view.plan()
        assert trajectory is not None
        assert requests[-1]["execute"] is True
        assert np.allclose(requests[-1]["goal"]["joints"], np.radians([45.0, -30.0]))
        assert view.scene.trace_m is not None
        assert "plan: 5 points" in view.panel.message

        view.panel.sliders[0].value = 90.0
        assert view.plan() is None
        assert "plan failed: unreachable: too far" in view.panel.message
    finally:
        queryable.undeclare()


def test_view_started_late_fetches_the_latest_model(
    zenoh_session: Callable[[], zenoh.Session],
) -> None:
    session = zenoh_session()
    with Service(session, ROBOT, "modelgen", handle_signals=False) as modelgen:
        latest = modelgen.latest(f"{keys.prefix(ROBOT)}/model/*")
        latest.publish(
            {keys.model_urdf(ROBOT): (_urdf("H1-L3(pivot=90,port=45)-L1"), "application/xml")}
        )
        server = start_server(0)
        with Service(zenoh_session(), ROBOT, "viewer", handle_signals=False) as service:
            view = LiveView(service, server)
            try:
                view.fetch_latest(timeout_s=2.0)
                assert view.scene.arm is not None
                assert view.scene.arm.sequence == "H1-L3(pivot=90,port=45)-L1"
                assert "j2_link" in view.scene.shown_links
            finally:
                view.close()
                server.stop()


def test_moirs_view_runs_as_a_service_and_stops_on_sigint(
    zenoh_router: Any, zenoh_session: Callable[[], zenoh.Session], subprocess_env: dict[str, str]
) -> None:
    child = subprocess.Popen(
        [
            *MOIRS,
            "view",
            "--port",
            "0",
            "--robot",
            ROBOT,
            "--connect",
            zenoh_router.endpoint,
        ],
        env=subprocess_env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        session = zenoh_session()

        def alive() -> bool:
            replies = session.liveliness().get(keys.alive(ROBOT, "viewer"), timeout=0.5)
            return any(reply.ok is not None for reply in replies)

        wait_for(alive, timeout_s=30.0, what="the viewer's liveliness token")
        child.send_signal(signal.SIGINT)
        out, _ = child.communicate(timeout=15)
        assert child.returncode in (0, 130), out  # 130: "interrupted", as for any Ctrl-C
        assert "Traceback" not in out, out
        assert re.search(r"moirs view: http://127\.0\.0\.1:\d+/", out), out
    finally:
        if child.poll() is None:
            child.kill()


def test_view_survives_model_changes_under_a_flood_of_joint_states(
    live: tuple[LiveView, zenoh.Session], caplog: pytest.LogCaptureFixture
) -> None:
    # The bus keeps publishing the old chain's states while modelgen swaps the arm (3 -> 1
    # -> 3 DoF...): the view must follow every model with no error, and say why it skips.
    view, session = live
    sequences = ["H1-H4-L4", "H1", "H1-L1", "H1-H4-L4", "H1", "H1-H4-L4"]
    names = {1: ["joint_1"], 2: ["joint_1", "joint_2"], 3: ["joint_1", "joint_2", "joint_3"]}
    stop = threading.Event()

    def flood() -> None:
        publisher = session.declare_publisher(keys.bus_joint_states(ROBOT))
        i = 0
        while not stop.wait(0.002):  # about the bus's feedback rate, 500 Hz
            dof = 1 + i % 3
            state = {"stamp_ns": i + 1, "name": names[dof], "position": [0.01 * i] * dof}
            publisher.put(json.dumps({**state, "velocity": [], "effort": []}))
            i += 1
        publisher.undeclare()

    thread = threading.Thread(target=flood, daemon=True)
    thread.start()
    try:
        for text in sequences:
            session.put(keys.model_urdf(ROBOT), _urdf(text))
            _wait_for_arm(view, text)
    finally:
        stop.set()
        thread.join(5.0)
    assert view.service.failed == 0
    assert view.service.rejected == 0
    assert not [r for r in caplog.records if r.levelno >= logging.WARNING], caplog.text


def _wait_for_arm(view: LiveView, text: str) -> None:
    """Wait until ``view`` shows ``text`` with its sliders, and joint states move it again."""
    dof = parse_sequence(text).dof

    def shown() -> bool:
        arm = view.scene.arm
        return arm is not None and arm.sequence == text and len(view.panel.sliders) == dof

    wait_for(shown, what=f"the view of {text}")
    drawn = view.scene.q_rad.copy()

    def moving() -> bool:  # the view did not stall on the change
        q = view.scene.q_rad
        return q.shape == (dof,) and not np.allclose(q, drawn)

    wait_for(moving, what=f"joint motion of {text}")
