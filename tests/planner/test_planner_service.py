"""The planner service over real Zenoh sessions (in-process router on loopback)."""

from __future__ import annotations

import time

import numpy as np
import pytest

from common.fabric import keys
from common.fabric.messages import JointState, ModelInfo, PlanRequest, Scene, Status, Trajectory
from common.fabric.service import ReplyError, Service, put, request
from common.model.kinematics import build_model
from common.model.limits import arm_limits, limits_to_yaml
from common.model.robot import build_robot
from common.model.scene import farm_cell_scene, scene_targets
from common.model.sequence import model_id, parse_sequence
from common.model.srdf import build_srdf
from common.model.urdf import sequence_to_urdf
from moirs.cli import main as moirs_main
from moirs.exits import ExitCode
from services.planner.service import Planner
from tests.conftest import wait_for

ROBOT = "plannertest"
DEFAULT_ARM = "H1-L3(pivot=90,port=45)-L1"


def _publish_model(latest, sequence: str) -> str:
    """What modelgen puts on model/*: URDF, SRDF, limits, then the info."""
    seq = parse_sequence(sequence)
    info = ModelInfo(
        model_id=model_id(seq),
        dof=seq.dof,
        joint_names=tuple(f"joint_{i + 1}" for i in range(seq.dof)),
        sequence=sequence,
    )
    srdf, _ = build_srdf(build_robot(seq))
    prefix = keys.prefix(ROBOT)
    latest.publish(
        {
            f"{prefix}/model/urdf": (sequence_to_urdf(seq), "application/xml"),
            f"{prefix}/model/srdf": (srdf, "application/xml"),
            f"{prefix}/model/limits": (
                limits_to_yaml(arm_limits(build_model(seq))),
                "application/yaml",
            ),
            keys.model_info(ROBOT): info,
        }
    )
    return info.model_id


@pytest.fixture
def system(zenoh_session):
    """A planner service, a stand-in modelgen (publisher of model/*) and a client session."""
    planner_session, modelgen_session, client = zenoh_session(), zenoh_session(), zenoh_session()
    with (
        Service(planner_session, ROBOT, "planner", handle_signals=False) as svc,
        Service(modelgen_session, ROBOT, "modelgen", handle_signals=False) as gen,
    ):
        planner = Planner(svc, model_timeout_s=0.5)
        planner.start()
        latest = gen.latest(f"{keys.prefix(ROBOT)}/model/*")
        yield planner, latest, client


def _plan(client, body: dict, timeout_s: float = 10.0) -> Trajectory:
    return request(
        client,
        keys.planner_plan(ROBOT),
        Trajectory,
        PlanRequest.from_dict(body),
        timeout_s=timeout_s,
    )


def _first_plan(model: str) -> dict:
    """A plan for ``model`` that waits for the planner to load it (and to warm up: seconds
    under load; issue 21 item 1)."""
    body = {"goal": {"joints": [0.1] * 3}, "start": [0.0] * 3, "model_id": model}
    return {**body, "options": {"model_wait": 30.0}}


def _error(client, body: dict) -> ReplyError:
    with pytest.raises(ReplyError) as err:
        _plan(client, body)
    return err.value


def test_plan_end_to_end_over_zenoh(system):
    planner, latest, client = system
    goal = {"goal": {"joints": [0.3, -0.4, 0.1]}, "start": [0.0, 0.0, 0.0]}
    assert _error(client, goal).kind == "no_model"

    # A plan sent right after modelgen published the model waits for the planner to load it
    # (issue 21 item 1): the client names the model it saw, and gets a plan for it.
    first = _publish_model(latest, DEFAULT_ARM)
    reply = _plan(client, {**goal, "model_id": first, "options": {"model_wait": 30.0}}, 40.0)
    assert reply.model_id == first
    assert planner.status is not None and planner.status.status.state == "ready"
    assert planner.status.status.model_id == first
    assert reply.joint_names == ("joint_1", "joint_2", "joint_3")
    assert np.allclose(reply.points[0].q, [0, 0, 0]) and np.allclose(
        reply.points[-1].q, goal["goal"]["joints"]
    )
    for name in (
        "planning_time_s",
        "timing_time_s",
        "path_length_rad",
        "duration_s",
        "max_torque_ratio",
    ):
        assert reply.stats[name] >= 0.0, name

    # Default start: the last joint state on the bus.
    put(
        client,
        keys.bus_joint_states(ROBOT),
        JointState(
            stamp_ns=time.time_ns(),
            name=("joint_1", "joint_2", "joint_3"),
            position=(0.1, 0.0, 0.0),
            velocity=(),
            effort=(),
        ),
    )
    wait_for(lambda: planner.joint_state is not None, timeout_s=30.0, what="the joint state")
    assert np.allclose(_plan(client, {"goal": goal["goal"]}).points[0].q, [0.1, 0, 0])

    # execute: true puts the same trajectory on bus/trajectory, and the reply carries what the
    # bus said (here the test answers as the bus: accepted).
    received: list[Trajectory] = []

    def on_trajectory(sample) -> None:  # a zenoh.Sample
        received.append(Trajectory.from_json(sample.payload.to_bytes()))
        put(client, keys.bus_status(ROBOT), Status("executing", "trajectory", first))

    sub = client.declare_subscriber(keys.bus_trajectory(ROBOT), on_trajectory)
    executed = _plan(client, {**goal, "execute": True})
    wait_for(lambda: bool(received), timeout_s=30.0, what="the trajectory on bus/trajectory")
    assert received[0].points == executed.points and received[0].model_id == first
    assert executed.stats["executed"] is True
    assert executed.stats["bus"]["accepted"] is True
    sub.undeclare()

    # The scene: put, served back, and planned around.
    scene = farm_cell_scene()
    put(client, keys.scene(ROBOT), scene)
    wait_for(
        lambda: request(client, keys.scene(ROBOT), Scene).obstacles == scene.obstacles,
        what="the planner to serve the scene",
    )
    target = scene_targets(scene)["plant_2"]
    to_plant = _plan(client, {"goal": {"position": target.tolist()}, "start": [0, 0, 0]})
    assert to_plant.stats["planner"] in ("direct", "roadmap", "RRTConnect")

    # A model change: the old id is refused, the new model is planned for (an empty cell).
    put(client, keys.scene(ROBOT), Scene())
    wait_for(
        lambda: not planner.scene.obstacles,
        timeout_s=30.0,
        what="the planner to take the empty scene",
    )
    # Fired right after the model change, a plan for the new model gets a plan, not
    # stale_model (issue 21 item 1); then the old id is refused at once.
    second = _publish_model(latest, "H1-H4-H4-L1-L4-L2")
    six = _plan(client, {"goal": {"joints": [0.2] * 6}, "start": [0.0] * 6, "model_id": second})
    assert six.model_id == second and len(six.points[0].q) == 6
    assert planner.status.status.state == "ready" and planner.status.status.model_id == second
    t0 = time.monotonic()
    stale = _error(client, {**goal, "model_id": first, "options": {"model_wait": 30.0}})
    assert stale.kind == "stale_model" and first in stale.message
    assert time.monotonic() - t0 < 15.0  # refused at once, not after the 30 s wait


def test_errors_over_zenoh(system):
    planner, latest, client = system
    model = _publish_model(latest, DEFAULT_ARM)
    _plan(client, _first_plan(model), 40.0)
    reply = next(iter(client.get(keys.planner_plan(ROBOT), payload=b"{not json", timeout=5)))
    assert reply.err is not None and b"bad_request" in reply.err.payload.to_bytes()
    assert _error(client, {"goal": {"joints": [0, 0]}, "start": [0, 0, 0]}).kind == "bad_request"
    assert _error(client, {"goal": {"joints": [0, 0, 0]}}).kind == "bad_request"  # no start
    unreachable = _error(client, {"goal": {"position": [2.0, 0, 0]}, "start": [0, 0, 0]})
    assert unreachable.kind == "unreachable" and "mm away" in unreachable.message
    assert (
        _error(
            client,
            {"goal": {"joints": [0, 0, 0]}, "start": [0, 0, 0], "options": {"planner": "nope"}},
        ).kind
        == "bad_request"
    )
    # A model announced on model/info but not yet loaded is never planned for: the request
    # waits for it (options.model_wait), then is refused.
    planner.announced = "mod3-not-loaded-yet"
    waited = _error(
        client, {"goal": {"joints": [0, 0, 0]}, "start": [0, 0, 0], "options": {"model_wait": 0.2}}
    )
    assert waited.kind == "stale_model" and "still loading after 0.2 s" in waited.message
    # withdrawn (the chain went empty) while a model is loaded: said so, not "model None"
    planner.announced = None
    withdrawn = _error(
        client,
        {
            "goal": {"joints": [0, 0, 0]},
            "start": [0, 0, 0],
            "model_id": planner.model.model_id,
            "options": {"model_wait": 0.2},
        },
    )
    assert withdrawn.kind == "stale_model" and "the model was withdrawn" in withdrawn.message
    assert "None" not in withdrawn.message
    planner.announced = planner.model.model_id
    bad_wait = {"goal": {"joints": [0, 0, 0]}, "start": [0, 0, 0], "options": {"model_wait": -1}}
    assert _error(client, bad_wait).kind == "bad_request"
    assert planner.svc.rejected >= 1  # the bad payloads were counted, and the service goes on
    assert _plan(client, {"goal": {"joints": [0.3, -0.4, 0.1]}, "start": [0, 0, 0]}).points


def test_moirs_plan_cli(system, zenoh_router, capsys):
    _planner, latest, client = system
    model = _publish_model(latest, DEFAULT_ARM)
    _plan(client, _first_plan(model), 40.0)
    common = ["--robot", ROBOT, "--connect", zenoh_router.endpoint]
    code = moirs_main(
        ["plan", "--target", "plant_3", "--scene", "farm_cell", "--start", "0,0,0", *common]
    )
    out = capsys.readouterr().out
    assert code == 0 and "duration" in out and "joint_3=" in out
    code = moirs_main(["plan", "--position", "2,0,0", "--start", "0,0,0", *common])
    # (the in-process service logs to stderr too; the CLI's own error is one line)
    errors = [
        line
        for line in capsys.readouterr().err.splitlines()
        if line.startswith("moirs plan: error:")
    ]
    # (an error reply is "refused by the system": moirs.exits, issue 24)
    assert code == ExitCode.REFUSED and len(errors) == 1
    assert "unreachable" in errors[0] and "mm away" in errors[0]


def test_a_scene_put_right_before_a_plan_is_in_force_for_that_plan(system):
    """The scene's callback and the plan's ran on threads of their own: a plan sent right
    after a scene put could be planned with the scene before it. Now both are taken in arrival
    order (common/fabric/ordering.py): each plan names the version of the scene just put."""
    planner, latest, client = system
    model = _publish_model(latest, DEFAULT_ARM)
    _plan(client, _first_plan(model), 40.0)
    far = {"shape": "box", "size": [0.05, 0.05, 0.05], "pose": {"position": [3.0, 3.0, 0.0]}}
    for k in range(10):
        version = planner.scene_version
        put(client, keys.scene(ROBOT), Scene.from_dict({"obstacles": [{"name": f"b{k}", **far}]}))
        goal = [0.1 * (k % 3), 0.0, 0.0]  # the first a goal at the start: a path of length 0
        reply = _plan(client, {"goal": {"joints": goal}, "start": [0.0] * 3})
        assert reply.stats["scene_version"] == version + 1, (k, reply.stats["scene_version"])
