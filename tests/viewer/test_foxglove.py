"""Foxglove: the recorder's option and ``moirs foxglove``, checked against foxglove-sdk's schemas.

The WebSocket client here is written to the published protocol (github.com/foxglove/ws-protocol
docs/spec.md: serverInfo, advertise, subscribe, binary Message Data frames), not taken from
foxglove-sdk. foxglove-sdk 0.30's server selects the subprotocol ``foxglove.sdk.v1`` (the
successor name of ``foxglove.websocket.v1``, which it refuses); ``moirs foxglove`` relays
either, and the live test runs once offering each name alone, as Foxglove's reference client
and Lichtblick offer only ``foxglove.websocket.v1``.
"""

from __future__ import annotations

import json
import struct
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

import jsonschema
import numpy as np
import pinocchio as pin
import pytest
import zenoh
from mcap.reader import make_reader
from websockets.sync.client import connect

from common.fabric import keys
from common.fabric.messages import JointState
from common.fabric.service import Service, put
from common.model.robot import build_robot
from common.model.scene import farm_cell_scene
from common.model.sequence import parse_sequence
from common.model.urdf import sequence_to_urdf
from services.foxglove.layout import LAYOUT_PATH, layout_json
from services.foxglove.messages import SCHEMAS_DIR, schema_bytes
from services.foxglove.service import FoxgloveServer
from services.recorder.record import Recorder, RecorderOptions
from services.ros2_bridge.frames import link_tree
from tests.conftest import run_moirs, wait_for

SEQUENCE = "H1-L3(pivot=90,port=45)-L1"
JOINTS = ("joint_1", "joint_2", "joint_3")
FRAME_TRANSFORMS, SCENE_UPDATE = "foxglove.FrameTransforms", "foxglove.SceneUpdate"


def _pose(transform: dict[str, Any]) -> np.ndarray:
    t, r = transform["translation"], transform["rotation"]
    m = np.eye(4)
    m[:3, :3] = pin.Quaternion(r["w"], r["x"], r["y"], r["z"]).matrix()
    m[:3, 3] = (t["x"], t["y"], t["z"])
    return m


def _check_tree(edges: dict[str, dict[str, Any]], q: np.ndarray) -> None:
    """Composed parent <- child transforms equal pinocchio's placement of every link at q."""
    robot = build_robot(parse_sequence(SEQUENCE), geometry=False)
    data = robot.model.createData()
    pin.framesForwardKinematics(robot.model, data, q)
    links = {f.name for f in robot.model.frames if f.type == pin.FrameType.BODY}
    assert set(edges) | {"base_link"} == links
    for link in links - {"base_link"}:
        pose, frame = np.eye(4), link
        while frame != "base_link":
            pose = _pose(edges[frame]) @ pose
            frame = edges[frame]["parent_frame_id"]
        np.testing.assert_allclose(
            pose, data.oMf[robot.model.getFrameId(link)].homogeneous, atol=1e-9
        )


def test_shipped_schemas_are_foxglove_sdks_and_the_layout_is_current() -> None:
    for name in (FRAME_TRANSFORMS, SCENE_UPDATE):
        schema = json.loads(schema_bytes(name))
        assert schema["title"] == name and "foxglove-sdk" in schema["$comment"]
        jsonschema.Draft7Validator.check_schema(schema)
    assert "MIT License" in (SCHEMAS_DIR / "LICENSE").read_text()
    assert LAYOUT_PATH.read_text() == layout_json()
    layout = json.loads(LAYOUT_PATH.read_text())
    three_d = layout["content"]["items"][0]["content"]
    assert three_d["panelType"] == "ThreeDee" and three_d["config"]["followTf"] == "base_link"
    assert set(three_d["config"]["topics"]) == {
        "moirs/arm/foxglove/arm",
        "moirs/arm/foxglove/obstacles",
    }


def _record(session: zenoh.Session, path: Path, configurations: list[np.ndarray]) -> Recorder:
    options = RecorderOptions(output=str(path), key_expr=keys.robot_all(), foxglove=True)
    with Recorder(session, options) as recorder:
        time.sleep(0.3)
        put(
            session,
            keys.model_urdf(),
            (sequence_to_urdf(parse_sequence(SEQUENCE)), "application/xml"),
        )
        put(session, keys.scene(), farm_cell_scene())
        put(
            session, keys.bus_joint_states(), JointState(1, ("j1",), (0.0,), (), ())
        )  # not this arm's
        for i, q in enumerate(configurations):
            put(
                session,
                keys.bus_joint_states(),
                JointState(100 + i, JOINTS, tuple(q.tolist()), (), ()),
            )
        wait_for(lambda: recorder.message_count >= len(configurations) + 3, 10, "the recorder")
    return recorder


def test_recorder_writes_frame_transforms_and_scenes_that_validate(
    zenoh_session: Any, tmp_path: Path
) -> None:
    rng = np.random.default_rng(11)
    configurations = [rng.uniform(-2.5, 2.5, 3) for _ in range(30)]
    path = tmp_path / "rec.mcap"
    recorder = _record(zenoh_session(), path, configurations)
    assert recorder.foxglove is not None and recorder.foxglove.errors == 1  # the j1 state
    messages: dict[str, list[dict[str, Any]]] = defaultdict(list)
    with path.open("rb") as f:
        for schema, channel, message in make_reader(f).iter_messages(log_time_order=True):
            if not channel.topic.startswith("moirs/arm/foxglove/"):
                continue
            assert channel.metadata["zenoh_kind"] == "derived"
            assert schema is not None and schema.encoding == "jsonschema"
            assert schema.data == schema_bytes(schema.name)  # foxglove-sdk's, unchanged
            obj = json.loads(message.data)
            jsonschema.validate(obj, json.loads(schema.data))
            messages[channel.topic].append(obj)
    transforms = messages["moirs/arm/foxglove/transforms"]
    assert len(transforms) == 1 + len(configurations)  # the fixed joints, then each state
    static = {t["child_frame_id"]: t for t in transforms[0]["transforms"]}
    for i, (q, frames) in enumerate(zip(configurations, transforms[1:], strict=True)):
        _check_tree({**static, **{t["child_frame_id"]: t for t in frames["transforms"]}}, q)
        # stamped with the joint state's own stamp_ns, not the recorder's clock
        assert {(t["timestamp"]["sec"], t["timestamp"]["nsec"]) for t in frames["transforms"]} == {
            (0, 100 + i)
        }
    (arm,) = messages["moirs/arm/foxglove/arm"]
    tree = link_tree(sequence_to_urdf(parse_sequence(SEQUENCE)))
    drawn = sum(len(e["cubes"]) + len(e["cylinders"]) + len(e["spheres"]) for e in arm["entities"])
    assert drawn == len(tree.parts) and drawn > 10
    assert {e["frame_id"] for e in arm["entities"]} == {p.link for p in tree.parts}
    assert all(e["frame_locked"] for e in arm["entities"]) and arm["deletions"][0]["type"] == 1
    obstacles = messages["moirs/arm/foxglove/obstacles"]
    names = [o.name for o in farm_cell_scene().obstacles]
    assert [e["id"] for e in obstacles[-1]["entities"]] == [f"obstacle/{n}" for n in names]


def test_record_cli_has_the_option_on_by_default(
    zenoh_router: Any, subprocess_env: dict[str, str], tmp_path: Path
) -> None:
    import argparse

    from services.recorder.record import add_arguments, options_from_args

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    parser.add_argument("--robot", default="arm")
    assert options_from_args(parser.parse_args(["-o", "x.mcap"])).foxglove is True
    assert options_from_args(parser.parse_args(["-o", "x.mcap", "--no-foxglove"])).foxglove is False


SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]


class ProtocolClient:
    """A client of the spec: JSON ops as text frames, message data as binary frames."""

    def __init__(self, url: str, subprotocols: list[str] = SUBPROTOCOLS) -> None:
        self.ws = connect(url, subprotocols=subprotocols, open_timeout=10)  # type: ignore[arg-type]
        assert self.ws.subprotocol in subprotocols
        self.channels: dict[str, dict[str, Any]] = {}
        self.server_info: dict[str, Any] | None = None

    def read_until_advertised(self, topics: set[str], timeout_s: float = 10) -> None:
        deadline = time.monotonic() + timeout_s
        while not topics <= set(self.channels):
            frame = self.ws.recv(timeout=max(0.1, deadline - time.monotonic()))
            assert isinstance(frame, str), "only JSON ops before we subscribe"
            op = json.loads(frame)
            if op["op"] == "serverInfo":
                self.server_info = op
            elif op["op"] == "advertise":
                self.channels.update({c["topic"]: c for c in op["channels"]})

    def subscribe(self, topic: str, subscription_id: int) -> None:
        channel_id = self.channels[topic]["id"]
        self.ws.send(
            json.dumps(
                {
                    "op": "subscribe",
                    "subscriptions": [{"id": subscription_id, "channelId": channel_id}],
                }
            )
        )

    def messages(self, n: int, timeout_s: float = 15) -> list[tuple[int, int, bytes]]:
        """``n`` Message Data frames as (subscription id, receive time ns, payload)."""
        out: list[tuple[int, int, bytes]] = []
        deadline = time.monotonic() + timeout_s
        while len(out) < n:
            frame = self.ws.recv(timeout=max(0.1, deadline - time.monotonic()))
            if isinstance(frame, bytes):
                assert frame[0] == 0x01, f"opcode {frame[0]}"
                subscription, stamp = struct.unpack_from("<IQ", frame, 1)
                out.append((subscription, stamp, frame[13:]))
        return out


@pytest.mark.parametrize("subprotocol", SUBPROTOCOLS)
def test_websocket_client_subscribes_and_gets_frame_transforms_that_validate(
    zenoh_session: Any, subprotocol: str
) -> None:
    session = zenoh_session()
    with Service(session, "arm", "foxglove", handle_signals=False) as svc:
        server = FoxgloveServer(svc, port=0, scene_period_s=0.2).start()
        try:
            client = ProtocolClient(f"ws://127.0.0.1:{server.port}", [subprotocol])
            assert client.ws.subprotocol == subprotocol
            transforms_topic, arm_topic = "moirs/arm/foxglove/transforms", "moirs/arm/foxglove/arm"
            client.read_until_advertised({transforms_topic, arm_topic, keys.bus_joint_states()})
            assert client.server_info is not None and client.server_info["name"] == "moirs arm"
            channel = client.channels[transforms_topic]
            assert (channel["encoding"], channel["schemaName"], channel["schemaEncoding"]) == (
                "json",
                FRAME_TRANSFORMS,
                "jsonschema",
            )
            schema = json.loads(channel["schema"])
            assert schema == json.loads(schema_bytes(FRAME_TRANSFORMS))
            client.subscribe(transforms_topic, 7)
            client.subscribe(arm_topic, 8)
            time.sleep(0.3)
            put(
                session,
                keys.model_urdf(),
                (sequence_to_urdf(parse_sequence(SEQUENCE)), "application/xml"),
            )
            wait_for(lambda: server.translator.tree is not None, 10, "the server to read the URDF")
            rng = np.random.default_rng(5)
            sent = [rng.uniform(-2.5, 2.5, 3) for _ in range(10)]
            for i, q in enumerate(sent):
                put(
                    session,
                    keys.bus_joint_states(),
                    JointState(i, JOINTS, tuple(q.tolist()), (), ()),
                )
                time.sleep(0.01)
            got: dict[int, list[dict[str, Any]]] = defaultdict(list)
            while len([m for m in got[7] if len(m["transforms"]) > 11]) < len(sent) or not got[8]:
                for subscription, stamp, payload in client.messages(1):
                    assert stamp > 1_700_000_000 * 10**9
                    got[subscription].append(json.loads(payload))
            with_states = [m for m in got[7] if len(m["transforms"]) > 11]
            for q, message in zip(sent, with_states, strict=True):
                jsonschema.validate(message, schema)
                _check_tree({t["child_frame_id"]: t for t in message["transforms"]}, q)
            jsonschema.validate(got[8][0], json.loads(client.channels[arm_topic]["schema"]))
            client.ws.close()
        finally:
            server.close()


def test_the_relay_refuses_a_client_without_a_foxglove_subprotocol(zenoh_session: Any) -> None:
    from websockets.exceptions import InvalidHandshake

    with Service(zenoh_session(), "arm", "foxglove", handle_signals=False) as svc:
        server = FoxgloveServer(svc, port=0)
        try:
            with pytest.raises(InvalidHandshake, match="400"):
                connect(f"ws://127.0.0.1:{server.port}", subprotocols=["bogus.v1"])  # type: ignore[list-item]
            # and the sdk's own server, behind the relay, refuses the old name: the relay's reason
            with pytest.raises(InvalidHandshake, match="400"):
                connect(
                    f"ws://127.0.0.1:{server.server.port}",
                    subprotocols=["foxglove.websocket.v1"],  # type: ignore[list-item]
                )
        finally:
            server.close()


def test_foxglove_cli_refuses_a_bad_port(subprocess_env: dict[str, str]) -> None:
    result = run_moirs("foxglove", "--port", "70000", env=subprocess_env)
    assert result.returncode == 2 and "70000" in result.stderr


def test_a_recorder_started_after_the_model_asks_for_it(zenoh_session: Any, tmp_path: Path) -> None:
    session = zenoh_session()
    urdf = sequence_to_urdf(parse_sequence(SEQUENCE))

    def answer(query: zenoh.Query) -> None:  # what modelgen's LatestValues does
        query.reply(keys.model_urdf(), urdf.encode(), encoding=zenoh.Encoding("application/xml"))

    queryable = session.declare_queryable(keys.model_urdf(), answer)
    path = tmp_path / "late.mcap"
    options = RecorderOptions(output=str(path), key_expr=keys.robot_all(), foxglove=True)
    with Recorder(zenoh_session(), options) as recorder:
        time.sleep(0.3)
        for i in range(5):
            put(
                session, keys.bus_joint_states(), JointState(i, JOINTS, (0.1 * i, 0.0, 0.0), (), ())
            )
        wait_for(lambda: recorder.message_count >= 5, 10, "the recorder")
    queryable.undeclare()
    topics: dict[str, int] = defaultdict(int)
    with path.open("rb") as f:
        for _schema, channel, _message in make_reader(f).iter_messages():
            topics[channel.topic] += 1
    assert topics[keys.model_urdf()] == 1  # put before the recording, asked for at its start
    assert topics["moirs/arm/foxglove/arm"] == 1
    assert topics["moirs/arm/foxglove/transforms"] == 1 + 5  # fixed joints, then each state
