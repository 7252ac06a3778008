"""Hostile inputs of issue 14's table against a real planner over Zenoh: depth, size, scene.

The planner runs in this process on real Zenoh sessions (the fixture of
tests/planner/test_planner_service.py, with a stand-in modelgen).
"""

from __future__ import annotations

import json

import zenoh

from common.fabric import keys
from common.fabric.messages import Scene
from common.fabric.service import ReplyError, request
from tests.conftest import wait_for
from tests.planner.test_planner_service import DEFAULT_ARM, ROBOT, _plan, _publish_model, system

__all__ = ["system"]  # the fixture, shared with tests/planner/test_planner_service.py

GOAL = {"goal": {"joints": [0.3, -0.2, 0.4]}, "start": [0.0, 0.0, 0.0]}


def _raw_query(client: zenoh.Session, payload: bytes) -> ReplyError:
    for reply in client.get(keys.planner_plan(ROBOT), payload=payload, timeout=10.0):
        assert reply.err is not None, "a hostile request was answered with a plan"
        body = json.loads(reply.err.payload.to_bytes())["error"]
        return ReplyError(body["kind"], body["message"])
    raise AssertionError("no reply")


def test_depth_and_non_finite_and_size_are_bad_request(system) -> None:
    planner, latest, client = system
    _publish_model(latest, DEFAULT_ARM)
    wait_for(lambda: planner.model is not None, timeout_s=30, what="the model")
    deep = _raw_query(client, b"[" * 10_000 + b"]" * 10_000)
    assert deep.kind == "bad_request" and "nest deeper than 32 levels" in deep.message
    deep_object = _raw_query(
        client,
        json.dumps({**GOAL, "options": {"x": [[[[[[]]]]]] * 1}})
        .encode()
        .replace(b"[]", b"[" * 40 + b"]" * 40),
    )
    assert deep_object.kind == "bad_request" and "at /options/x/0/0" in deep_object.message
    inf = _raw_query(client, b'{"goal": {"joints": [0.1, 1e400, 0.2]}}')
    assert (
        inf.kind == "bad_request"
        and "at /goal/joints/1: 1e400 is not a finite number" in inf.message
    )
    huge = _raw_query(client, json.dumps({"goal": {"joints": [10**400, 0, 0]}}).encode())
    assert huge.kind == "bad_request" and "at /goal/joints/0" in huge.message
    big = _raw_query(client, json.dumps({**GOAL, "pad": "x" * 100_000}).encode())
    assert big.kind == "bad_request" and "over the limit of 65536 bytes" in big.message
    assert len(big.message) < 400
    # and the planner goes on planning
    assert _plan(client, GOAL).points


def test_a_10000_obstacle_scene_is_validated_whole_and_plans_name_their_scene(system) -> None:
    planner, latest, client = system
    _publish_model(latest, DEFAULT_ARM)
    wait_for(lambda: planner.model is not None, timeout_s=30, what="the model")
    first = _plan(client, GOAL)
    assert first.stats is not None and first.stats["scene_version"] == 0
    # 10,000 small boxes far from the arm, one of them named twice: refused as a whole
    boxes = [
        {
            "name": f"box{i}",
            "shape": "box",
            "size": [0.01, 0.01, 0.01],
            "pose": {"position": [5.0 + 0.02 * (i % 100), 5.0 + 0.02 * (i // 100), 0.0]},
        }
        for i in range(10_000)
    ]
    twice = [*boxes[:-1], {**boxes[-1], "name": "box7"}]
    client.put(keys.scene(ROBOT), json.dumps({"obstacles": twice}))
    wait_for(lambda: planner.svc.rejected >= 1, timeout_s=60, what="the scene's rejection")
    assert planner.scene_version == 0 and planner.scene.obstacles == ()
    # the good one replaces the scene only once it is validated whole
    client.put(keys.scene(ROBOT), json.dumps({"obstacles": boxes}))
    wait_for(lambda: planner.scene_version == 1, timeout_s=60, what="the 10,000-obstacle scene")
    served = request(client, keys.scene(ROBOT), Scene, timeout_s=10.0)
    assert len(served.obstacles) == 10_000
    # A plan against 10,000 obstacles is the planner's own speed question; the version a plan
    # used is this test's: a third, small scene, and the plan names it.
    client.put(keys.scene(ROBOT), json.dumps({"obstacles": boxes[:3]}))
    wait_for(lambda: planner.scene_version == 2, timeout_s=60, what="the small scene")
    second = _plan(client, GOAL, timeout_s=60.0)
    assert second.stats is not None and second.stats["scene_version"] == 2
