"""The bridge's and the export's conversions, over many cases: no Zenoh, no processes."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from common.fabric.exceptions import MessageError
from common.fabric.messages import JointState
from common.model.sequence import parse_sequence
from common.model.urdf import sequence_to_urdf
from services.ros2_bridge import convert, interfaces
from services.ros2_bridge.export import _joint_state_layout, _TfLayout
from services.ros2_bridge.frames import joint_transforms, link_tree

finite = st.floats(-1e6, 1e6, allow_nan=False)
names = st.lists(
    st.text("abcdefghij_", min_size=1, max_size=12), min_size=1, max_size=7, unique=True
)


@given(names=names, data=st.data())
def test_decode_joint_state_agrees_with_the_schema_decoder(
    names: list[str], data: st.DataObject
) -> None:
    n = len(names)
    stamp = data.draw(st.integers(0, 2**63 - 1))
    position = data.draw(st.lists(finite, min_size=n, max_size=n))
    velocity = data.draw(st.sampled_from([[], position]))
    message = JointState(stamp, tuple(names), tuple(position), tuple(velocity), ())
    payload = message.to_json()
    assert convert.decode_joint_state(payload) == JointState.from_json(payload)


@pytest.mark.parametrize(
    ("payload", "named"),
    [
        (b"{", "not UTF-8 JSON"),
        (b'{"stamp_ns": 1, "name": ["a"], "position": [1e400]}', "not a finite number"),
        (b'{"name": ["a"], "position": [1]}', "stamp_ns"),
        (b'{"stamp_ns": "1", "name": ["a"], "position": [1]}', "'1'"),
        (b'{"stamp_ns": true, "name": ["a"], "position": [1]}', "True"),
        (b'{"stamp_ns": 1, "name": ["a"], "position": ["x"]}', "'x'"),
        (b'{"stamp_ns": 1, "name": ["a", "b"], "position": [1]}', "name"),
        (b'{"stamp_ns": 1, "name": ["a"], "position": [1], "velocity": [1, 2]}', "velocity"),
    ],
)
def test_decode_joint_state_refuses_bad_payloads_naming_what_is_wrong(
    payload: bytes, named: str
) -> None:
    with pytest.raises(MessageError, match="JointState") as info:
        convert.decode_joint_state(payload)
    assert named in str(info.value)


def test_decode_joint_state_refuses_oversized_payloads() -> None:
    big = json.dumps({"stamp_ns": 1, "name": ["a"] * 20000, "position": [0] * 20000}).encode()
    with pytest.raises(MessageError, match="over the limit"):
        convert.decode_joint_state(big)


@pytest.mark.parametrize("nv", [0, 6])
def test_batched_joint_state_cdr_is_byte_for_byte_rosbags(nv: int) -> None:
    rng = np.random.default_rng(nv)
    joint_names = tuple(f"joint_{i}" for i in range(1, 7))
    layout = _joint_state_layout(joint_names, nv, 0)
    numbers = rng.normal(size=(200, 6 + nv)) * 10.0 ** rng.integers(-8, 8, size=(200, 1))
    stamps = rng.integers(0, 2**31 * 10**9, size=200)  # ROS Time.sec is an int32
    rendered = layout.render(numbers, np.stack(np.divmod(stamps, 10**9), axis=1))
    for row, stamp, cdr in zip(numbers, stamps, rendered, strict=True):
        message = JointState(
            int(stamp), joint_names, tuple(row[:6].tolist()), tuple(row[6:].tolist()), ()
        )
        assert cdr == interfaces.serialize(convert.joint_state(message), interfaces.JOINT_STATE)


@pytest.mark.parametrize(
    "sequence", ["H1-L3(pivot=90,port=45)-L1", "H1-H3(pivot=90)-H3-L3-L3-L1", "H3-L4"]
)
def test_batched_tf_equals_per_message_tf(sequence: str) -> None:
    tree = link_tree(sequence_to_urdf(parse_sequence(sequence)))
    joints = tree.moving_joint_names
    rng = np.random.default_rng(len(joints))
    q = rng.uniform(-np.pi, np.pi, size=(100, len(joints)))
    stamps = rng.integers(0, 2**31 * 10**9, size=100)  # ROS Time.sec is an int32
    rendered = _TfLayout(tree).render(joints, q, np.stack(np.divmod(stamps, 10**9), axis=1))
    for row, stamp, cdr in zip(q, stamps, rendered, strict=True):
        batched = interfaces.deserialize(cdr, interfaces.TF_MESSAGE)
        one = convert.tf_message(
            joint_transforms(tree, dict(zip(joints, row, strict=True))), int(stamp)
        )
        assert [t.child_frame_id for t in batched.transforms] == [
            t.child_frame_id for t in one.transforms
        ]
        for a, b in zip(batched.transforms, one.transforms, strict=True):
            assert a.header.frame_id == b.header.frame_id and a.header.stamp == b.header.stamp
            ra, rb = a.transform.rotation, b.transform.rotation
            qa, qb = np.array([ra.x, ra.y, ra.z, ra.w]), np.array([rb.x, rb.y, rb.z, rb.w])
            assert (
                min(np.abs(qa - qb).max(), np.abs(qa + qb).max()) < 1e-12
            )  # q and -q: one rotation
            ta, tb = a.transform.translation, b.transform.translation
            np.testing.assert_allclose([ta.x, ta.y, ta.z], [tb.x, tb.y, tb.z], atol=1e-15)


@given(data=st.data())
def test_trajectory_round_trips_through_joint_trajectory(data: st.DataObject) -> None:
    from common.fabric.messages import Trajectory, TrajectoryPoint

    n = data.draw(st.integers(1, 6))
    m = data.draw(st.integers(1, 12))
    times = sorted(data.draw(st.lists(st.integers(0, 10**10), min_size=m, max_size=m)))
    row = st.lists(st.floats(-10, 10, allow_nan=False), min_size=n, max_size=n)
    points = tuple(
        TrajectoryPoint(
            t / 1e9, tuple(data.draw(row)), tuple(data.draw(row)), tuple(data.draw(row))
        )
        for t in times
    )
    joints = tuple(f"j{i}" for i in range(n))
    original = Trajectory("m1", joints, points)
    ros = convert.joint_trajectory(original)
    back = convert.trajectory(
        interfaces.deserialize(
            interfaces.serialize(ros, interfaces.JOINT_TRAJECTORY), interfaces.JOINT_TRAJECTORY
        ),
        "m1",
        joints,
    )
    assert back.joint_names == joints
    for a, b in zip(back.points, original.points, strict=True):
        assert abs(a.t - b.t) < 1e-9 and a.q == b.q and a.v == b.v and a.a == b.a
