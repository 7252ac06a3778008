"""``moirs export --ros2``: a real recording to a rosbag2, read back by rosbags (Jazzy types)."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import numpy as np
import zenoh
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore

from common.fabric import keys
from common.fabric.messages import JointState, Status, Trajectory, TrajectoryPoint
from common.fabric.service import put
from common.model.sequence import parse_sequence
from common.model.urdf import sequence_to_urdf
from services.recorder.record import Recorder, RecorderOptions
from services.ros2_bridge.export import export_rosbag2
from services.ros2_bridge.frames import joint_transforms, link_tree
from tests.conftest import run_moirs, wait_for

SEQUENCE = "H1-L3(pivot=90,port=45)-L1"
JOINTS = ("joint_1", "joint_2", "joint_3")


def _record(session: zenoh.Session, path: Path, states: list[JointState], urdf: str) -> None:
    with Recorder(session, RecorderOptions(output=str(path), key_expr=keys.robot_all())) as rec:
        time.sleep(0.3)
        put(session, keys.model_urdf(), (urdf, "application/xml"))
        put(session, keys.bus_status(), Status(state="idle", reason="ready", model_id="m1"))
        put(
            session,
            keys.bus_trajectory(),
            Trajectory(
                "m1",
                JOINTS,
                (
                    TrajectoryPoint(0.0, (0, 0, 0), (0, 0, 0), (0, 0, 0)),
                    TrajectoryPoint(1.5, (0.1, 0.2, 0.3), (0, 0, 0), (0, 0, 0)),
                ),
            ),
        )
        session.put(keys.bus_joint_states(), b'{"stamp_ns": "bad"}')  # skipped, counted
        for state in states:
            put(session, keys.bus_joint_states(), state)
        wait_for(lambda: rec.message_count >= len(states) + 4, 10, "the recorder")


def _read(bag: Path) -> dict[str, list[tuple[int, Any]]]:
    out: dict[str, list[tuple[int, Any]]] = {}
    with AnyReader([bag], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        for connection, stamp, data in reader.messages():
            out.setdefault(connection.topic, []).append(
                (stamp, reader.deserialize(data, connection.msgtype))
            )
        types = {c.topic: c.msgtype for c in reader.connections}
    out["__types__"] = [(0, types)]
    return out


def test_export_writes_a_rosbag2_that_rosbags_reads_with_jazzy_types(
    zenoh_session: Any, tmp_path: Path
) -> None:
    session = zenoh_session()
    urdf = sequence_to_urdf(parse_sequence(SEQUENCE))
    rng = np.random.default_rng(3)
    states = [
        JointState(
            1_700_000_000_000_000_000 + i * 10_000_000,
            JOINTS,
            tuple(rng.uniform(-2, 2, 3).tolist()),
            (),
            (),
        )
        for i in range(200)
    ]
    rec = tmp_path / "rec.mcap"
    _record(session, rec, states, urdf)
    stats = export_rosbag2(rec, tmp_path / "bag")
    assert stats.skipped == 1
    assert stats.messages["/joint_states"] == 200 and stats.messages["/tf"] == 200
    bag = _read(tmp_path / "bag")
    assert bag["__types__"][0][1] == {
        "/joint_states": "sensor_msgs/msg/JointState",
        "/tf": "tf2_msgs/msg/TFMessage",
        "/tf_static": "tf2_msgs/msg/TFMessage",
        "/robot_description": "std_msgs/msg/String",
        "/moirs/status": "std_msgs/msg/String",
        "/moirs/joint_trajectory": "trajectory_msgs/msg/JointTrajectory",
    }
    assert [m.data for _, m in bag["/robot_description"]] == [urdf]
    assert json.loads(bag["/moirs/status"][0][1].data)["reason"] == "ready"
    ((_, traj),) = bag["/moirs/joint_trajectory"]
    assert list(traj.joint_names) == list(JOINTS)
    assert (
        traj.points[1].time_from_start.sec == 1
        and traj.points[1].time_from_start.nanosec == 500_000_000
    )
    np.testing.assert_array_equal(traj.points[1].positions, [0.1, 0.2, 0.3])
    tree = link_tree(urdf)
    stamps = [t for t, _ in bag["/joint_states"]]
    assert stamps == sorted(stamps)  # rosbag2 time = the recording's log time, in order
    for state, (_, js), (_, tf) in zip(states, bag["/joint_states"], bag["/tf"], strict=True):
        np.testing.assert_array_equal(js.position, state.position)
        assert js.header.stamp.sec * 10**9 + js.header.stamp.nanosec == state.stamp_ns
        expected = joint_transforms(tree, dict(zip(state.name, state.position, strict=True)))
        assert [t.child_frame_id for t in tf.transforms] == [e.child for e in expected]
        for t, e in zip(tf.transforms, expected, strict=True):
            r = t.transform.rotation
            np.testing.assert_allclose((r.x, r.y, r.z, r.w), e.rotation, atol=1e-12)
    ((_, static),) = bag["/tf_static"]
    assert len(static.transforms) == len(tree.joints) - 3  # every fixed joint
    # the storage is MCAP (rosbag2's metadata says so, and the file is one)
    metadata = (tmp_path / "bag" / "metadata.yaml").read_text()
    assert "storage_identifier: mcap" in metadata
    (mcap_file,) = (tmp_path / "bag").glob("*.mcap")
    assert mcap_file.read_bytes()[:8] == b"\x89MCAP0\r\n"


def test_export_cli_refuses_missing_input_and_existing_output(
    tmp_path: Path, subprocess_env: dict[str, str]
) -> None:
    missing = run_moirs(
        "export", "--ros2", str(tmp_path / "nope.mcap"), str(tmp_path / "out"), env=subprocess_env
    )
    assert (
        missing.returncode == 2
        and "nope.mcap" in missing.stderr
        and "does not exist" in missing.stderr
    )
    assert not (tmp_path / "out").exists()
    (tmp_path / "rec.mcap").write_bytes(b"")
    (tmp_path / "out").mkdir()
    exists = run_moirs(
        "export", "--ros2", str(tmp_path / "rec.mcap"), str(tmp_path / "out"), env=subprocess_env
    )
    assert exists.returncode == 2 and "exists already" in exists.stderr
    no_format = run_moirs(
        "export", str(tmp_path / "rec.mcap"), str(tmp_path / "o2"), env=subprocess_env
    )
    assert no_format.returncode == 2 and "--ros2" in no_format.stderr
