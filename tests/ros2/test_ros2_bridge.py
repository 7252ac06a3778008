"""The ROS 2 bridge against zenoh-ros2-sdk, a ROS 2 (rmw_zenoh) implementation no one here wrote.

The sdk reads message definitions from ``.msg`` files: it gets the ones the project ships
(``services/ros2_bridge/interfaces``), and its git download is replaced by a failure, so a
test that needed the network would fail rather than fetch. Its session is a real Zenoh peer
of the test router on 127.0.0.1 (multicast scouting off in its own default config).
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pinocchio as pin
import pytest
import zenoh
from zenoh_ros2_sdk import ROS2Publisher, ROS2Subscriber, message_registry
from zenoh_ros2_sdk.discovery import get_topic_names_and_types
from zenoh_ros2_sdk.qos import QosDurability, QosProfile
from zenoh_ros2_sdk.session import ZenohSession

from common.fabric import keys
from common.fabric.messages import JointState, ModelInfo, Status, Trajectory
from common.fabric.service import Service, put
from common.model.robot import build_robot
from common.model.sequence import model_id, parse_sequence
from common.model.urdf import sequence_to_urdf
from services.ros2_bridge import interfaces
from services.ros2_bridge.service import Ros2Bridge, bridge_config
from tests.conftest import wait_for

SEQUENCE = "H1-L3(pivot=90,port=45)-L1"
JOINTS = ("joint_1", "joint_2", "joint_3")
LATCHED = QosProfile(durability=QosDurability.TRANSIENT_LOCAL, history_depth=1)


def _no_download(*args: Any, **kwargs: Any) -> Any:
    raise AssertionError(f"zenoh-ros2-sdk tried to download message definitions: {args}")


def use_shipped_definitions(monkeypatch: pytest.MonkeyPatch) -> None:
    # A fresh registry per sdk session: the sdk's global one remembers the types it loaded
    # into the *previous* session's typestore and would not load them into a new one.
    monkeypatch.setattr(message_registry, "_registry", None)
    interfaces.zenoh_ros2_sdk_registry()
    monkeypatch.setattr(message_registry, "get_message_file_path", _no_download)
    monkeypatch.setattr(message_registry, "clone_to_cache", _no_download)


def sdk_session(endpoint: str) -> ZenohSession:
    host, port = endpoint.removeprefix("tcp/").rsplit(":", 1)
    return ZenohSession.get_instance(host, int(port))


@pytest.fixture
def sdk(zenoh_router: Any, monkeypatch: pytest.MonkeyPatch) -> Iterator[ZenohSession]:
    use_shipped_definitions(monkeypatch)
    session = sdk_session(zenoh_router.endpoint)
    yield session
    session.close()


class Collector:
    """Messages a callback got, with a wait.

    ``probe``: which messages are probes (:func:`until_heard`); those are counted in
    ``probes``, not kept in ``items``.
    """

    def __init__(self, probe: Callable[[Any], bool] | None = None) -> None:
        self.items: list[Any] = []
        self.probes = 0
        self.lock = threading.Lock()
        self._probe = probe

    def __call__(self, message: Any, *_: Any) -> None:
        with self.lock:
            if self._probe is not None and self._probe(message):
                self.probes += 1
            else:
                self.items.append(message)

    def wait(self, n: int, timeout_s: float = 10.0, what: str = "") -> list[Any]:
        wait_for(lambda: len(self.items) >= n, timeout_s, what or f"{n} messages")
        with self.lock:
            return list(self.items)

    def wait_until(
        self, pred: Callable[[Any], bool], timeout_s: float = 10.0, what: str = ""
    ) -> list[Any]:
        """The messages, once one of them is ``pred``'s."""

        def heard() -> bool:
            with self.lock:
                return any(pred(m) for m in self.items)

        wait_for(heard, timeout_s, what or f"a message of {pred}")
        with self.lock:
            return list(self.items)


#: the stamp of a probe joint state (:func:`until_heard`), none of the tests' own
PROBE_NS = 987_654_321


def _ns(stamp: Any) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def is_probe_state(message: Any) -> bool:
    """A /joint_states message made of a probe joint state."""
    return _ns(message.header.stamp) == PROBE_NS


def is_probe_tf(message: Any) -> bool:
    """A /tf message made of a probe joint state."""
    return bool(message.transforms) and _ns(message.transforms[0].header.stamp) == PROBE_NS


def until_heard(
    send: Callable[[], None], *collectors: Collector, what: str, timeout_s: float = 10.0
) -> None:
    """Send a probe until each of ``collectors`` has heard one: the routes from the bridge to
    the sdk subscribers are up. A new subscription takes a moment to reach the router and, from
    there, the bridge's session; what is published before is lost, not queued. The probes
    arrive in order, before anything published after them, and the collectors leave them out.
    """
    deadline = time.monotonic() + timeout_s
    while not all(c.probes for c in collectors):
        assert time.monotonic() < deadline, f"no probe heard within {timeout_s:g} s: {what}"
        send()
        heard = time.monotonic() + 0.1
        while not all(c.probes for c in collectors) and time.monotonic() < heard:
            time.sleep(0.005)  # the poll interval of a wait for the probe just sent


def probe_joint_state(session: zenoh.Session, names: tuple[str, ...] = JOINTS) -> None:
    put(session, keys.bus_joint_states(), JointState(PROBE_NS, names, (0.0,) * len(names), (), ()))


def wait_matched(publisher: ROS2Publisher, what: str, timeout_s: float = 10.0) -> None:
    """Until the sdk publisher's session knows a matching subscriber (the bridge's): until then
    a sample has nowhere to go."""
    wait_for(lambda: publisher.pub.matching_status.matching, timeout_s, what)


@pytest.fixture
def bridge(zenoh_router: Any) -> Iterator[tuple[zenoh.Session, Ros2Bridge]]:
    with (
        zenoh.open(bridge_config(zenoh_router.client_config())) as session,
        Service(session, "arm", "ros2", handle_signals=False) as svc,
    ):
        bridge = Ros2Bridge(svc)
        yield session, bridge
        bridge.close()


def publish_model(session: zenoh.Session) -> tuple[str, str]:
    sequence = parse_sequence(SEQUENCE)
    urdf = sequence_to_urdf(sequence)
    mid = model_id(sequence)
    put(session, keys.model_urdf(), (urdf, "application/xml"))
    put(
        session,
        keys.model_info(),
        ModelInfo(model_id=mid, sequence=SEQUENCE, dof=3, joint_names=JOINTS),
    )
    return urdf, mid


def test_shipped_msg_files_match_the_jazzy_typestore_and_the_sdk_hashes(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    from zenoh_ros2_sdk.utils import get_type_hash, load_dependencies_recursive

    written = interfaces.write_msg_files(tmp_path)
    # the released files (SOURCES) are shipped as they are, not generated
    sources = {interfaces.INTERFACES_DIR / s for s in interfaces.SOURCES}
    shipped = sorted(set(interfaces.INTERFACES_DIR.rglob("*.msg")) - sources)
    for source in sources:
        assert source.is_file() and (source.parents[1] / "LICENSE").is_file(), source
    assert [p.relative_to(tmp_path) for p in written] == [
        p.relative_to(interfaces.INTERFACES_DIR) for p in shipped
    ]
    for new, old in zip(written, shipped, strict=True):
        assert new.read_text() == old.read_text(), old
    registry = message_registry.MessageRegistry(str(interfaces.INTERFACES_DIR))
    monkeypatch.setattr(message_registry, "get_message_file_path", _no_download)
    for msgtype in interfaces.TOPIC_TYPES:
        path = registry.get_msg_file_path(msgtype)
        assert path is not None and interfaces.INTERFACES_DIR in path.parents
        text = path.read_text()
        deps = load_dependencies_recursive(msgtype, text, registry)
        # the sdk hashes the .msg text, rosbags its typestore: two computations, one answer
        assert get_type_hash(
            msgtype, msg_definition=text, dependencies=deps
        ) == interfaces.type_hash(msgtype)
    # and the value a real Jazzy graph prints (ros2 topic info -v /joint_states)
    assert interfaces.type_hash(interfaces.JOINT_STATE) == (
        "RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e"
    )


def test_sdk_subscriber_decodes_joint_states_and_a_late_joiner_gets_the_description(
    bridge: tuple[zenoh.Session, Ros2Bridge], sdk: ZenohSession
) -> None:
    session, ros = bridge
    urdf, _ = publish_model(session)
    wait_for(lambda: ros._tree is not None, 10, "the bridge to read the URDF")
    got = Collector(probe=is_probe_state)
    sub = ROS2Subscriber("/joint_states", interfaces.JOINT_STATE, got)
    until_heard(lambda: probe_joint_state(session), got, what="/joint_states")
    rng = np.random.default_rng(15)
    sent = []
    for i in range(50):
        q = rng.uniform(-2.5, 2.5, 3)
        message = JointState(
            stamp_ns=1_800_000_000_123_456_789 + i * 10_000_000,
            name=JOINTS,
            position=tuple(q.tolist()),
            velocity=tuple(rng.normal(size=3).tolist()),
            effort=(),
        )
        sent.append(message)
        put(session, keys.bus_joint_states(), message)
    received = got.wait(50, what="50 joint states at the sdk subscriber")
    sub.close()
    assert len(received) == 50
    for message, ros_msg in zip(sent, received, strict=True):
        assert list(ros_msg.name) == list(JOINTS)
        np.testing.assert_array_equal(ros_msg.position, message.position)
        np.testing.assert_array_equal(ros_msg.velocity, message.velocity)
        assert len(ros_msg.effort) == 0
        stamp = ros_msg.header.stamp
        assert stamp.sec * 1_000_000_000 + stamp.nanosec == message.stamp_ns

    # Published before this subscriber existed: transient local brings it anyway.
    description = Collector()
    late = ROS2Subscriber("/robot_description", interfaces.STRING, description, qos=LATCHED)
    (text,) = description.wait(1, what="/robot_description for a late joiner")
    late.close()
    assert text.data == urdf


def test_tf_composes_to_pinocchio_forward_kinematics(
    bridge: tuple[zenoh.Session, Ros2Bridge], sdk: ZenohSession
) -> None:
    session, ros = bridge
    publish_model(session)
    wait_for(lambda: ros._tree is not None, 10, "the bridge to read the URDF")
    tf, tf_static = Collector(probe=is_probe_tf), Collector()
    subs = [
        ROS2Subscriber("/tf", interfaces.TF_MESSAGE, tf),
        ROS2Subscriber("/tf_static", interfaces.TF_MESSAGE, tf_static, qos=LATCHED),
    ]
    # /tf_static is latched: the subscriber's query at its declaration brings it
    until_heard(lambda: probe_joint_state(session), tf, what="/tf")
    robot = build_robot(parse_sequence(SEQUENCE), geometry=False)
    rng = np.random.default_rng(7)
    configurations = [rng.uniform(-2.5, 2.5, 3) for _ in range(20)]
    for i, q in enumerate(configurations):
        put(session, keys.bus_joint_states(), JointState(i, JOINTS, tuple(q.tolist()), (), ()))
    moving = tf.wait(20, what="20 /tf messages")
    (static,) = tf_static.wait(1, what="/tf_static")
    for sub in subs:
        sub.close()

    def matrix(t: Any) -> np.ndarray:
        r, p = t.transform.rotation, t.transform.translation
        m = np.eye(4)
        m[:3, :3] = pin.Quaternion(r.w, r.x, r.y, r.z).matrix()
        m[:3, 3] = (p.x, p.y, p.z)
        return m

    statics = {t.child_frame_id: t for t in static.transforms}
    links = {f.name for f in robot.model.frames if f.type == pin.FrameType.BODY}
    for q, message in zip(configurations, moving, strict=True):
        edges = {**statics, **{t.child_frame_id: t for t in message.transforms}}
        assert set(edges) | {"base_link"} == links  # every link has a transform
        data = robot.model.createData()
        pin.framesForwardKinematics(robot.model, data, q)
        for link in links - {"base_link"}:
            pose, frame = np.eye(4), link
            while frame != "base_link":  # walk up the tree, composing parent <- child
                pose = matrix(edges[frame]) @ pose
                frame = edges[frame].header.frame_id
            expected = data.oMf[robot.model.getFrameId(link)].homogeneous
            np.testing.assert_allclose(pose, expected, atol=1e-9, err_msg=link)


def test_graph_lists_our_topics_with_their_types(
    bridge: tuple[zenoh.Session, Ros2Bridge], sdk: ZenohSession, zenoh_router: Any
) -> None:
    host, port = zenoh_router.endpoint.removeprefix("tcp/").rsplit(":", 1)
    topics = dict(get_topic_names_and_types(0, host, int(port), timeout=2.0))
    assert topics["/joint_states"] == ["sensor_msgs/msg/JointState"]
    assert topics["/robot_description"] == ["std_msgs/msg/String"]
    assert topics["/tf"] == ["tf2_msgs/msg/TFMessage"]
    assert topics["/tf_static"] == ["tf2_msgs/msg/TFMessage"]
    assert topics["/moirs/status"] == ["std_msgs/msg/String"]
    assert topics["/moirs/joint_trajectory"] == ["trajectory_msgs/msg/JointTrajectory"]
    # another domain sees none of them
    assert not dict(get_topic_names_and_types(7, host, int(port), timeout=1.0))


def _cosine(
    start: np.ndarray, goal: np.ndarray, duration_s: float, n: int = 31
) -> list[tuple[float, list[float]]]:
    """Points of a smooth start-to-goal move (positions only; the bridge derives v and a)."""
    s = (1 - np.cos(np.linspace(0, np.pi, n))) / 2
    return [(duration_s * k / (n - 1), list(start + si * (goal - start))) for k, si in enumerate(s)]


def _ros_trajectory(
    publisher: ROS2Publisher, names: list[str], rows: list[tuple[float, list[float]]]
) -> None:
    types = interfaces.typestore().types
    point = types["trajectory_msgs/msg/JointTrajectoryPoint"]
    duration = types["builtin_interfaces/msg/Duration"]
    empty = np.array([], dtype=np.float64)
    publisher.publish(
        header=types["std_msgs/msg/Header"](
            stamp=types["builtin_interfaces/msg/Time"](0, 0), frame_id=""
        ),
        joint_names=names,
        points=[
            point(
                positions=np.array(q, dtype=np.float64),
                velocities=empty,
                accelerations=empty,
                effort=empty,
                time_from_start=duration(int(t), round((t % 1) * 1e9)),
            )
            for t, q in rows
        ],
    )


def test_sdk_joint_trajectory_reaches_bus_trajectory_in_model_order_and_bad_ones_are_refused(
    bridge: tuple[zenoh.Session, Ros2Bridge], sdk: ZenohSession
) -> None:
    session, ros = bridge
    _, mid = publish_model(session)
    wait_for(lambda: ros._info is not None, 10, "the bridge to read model/info")
    got = Collector()
    session.declare_subscriber(
        keys.bus_trajectory(), lambda s: got(Trajectory.from_json(s.payload.to_bytes()))
    )
    publisher = ROS2Publisher("/moirs/joint_trajectory", interfaces.JOINT_TRAJECTORY)
    wait_matched(publisher, "the sdk publisher to see the bridge's subscriber")
    # joint names in another order than the model's: the bridge reorders them
    rows = [(0.0, [0.3, 0.1, 0.2]), (0.5, [0.4, 0.2, 0.3]), (1.25, [0.5, 0.3, 0.4])]
    _ros_trajectory(publisher, ["joint_3", "joint_1", "joint_2"], rows)
    (trajectory,) = got.wait(1, what="a trajectory on bus/trajectory")
    assert trajectory.model_id == mid and trajectory.joint_names == JOINTS
    assert [p.t for p in trajectory.points] == [0.0, 0.5, 1.25]
    assert [p.q for p in trajectory.points] == [(0.1, 0.2, 0.3), (0.2, 0.3, 0.4), (0.3, 0.4, 0.5)]
    assert trajectory.points[0].v == (0, 0, 0) and trajectory.points[-1].v == (0, 0, 0)
    np.testing.assert_allclose(trajectory.points[1].v, [0.2 / 1.25] * 3)

    # no points / ragged positions: refused by the bridge, counted, and it goes on
    before = ros.service.rejected
    _ros_trajectory(publisher, list(JOINTS), [])
    _ros_trajectory(publisher, list(JOINTS), [(0.0, [0.1, 0.2])])
    wait_for(lambda: ros.service.rejected >= before + 2, 10, "two rejections")
    # unknown joint names are not the bridge's business: the bus checks them as it does
    # for any trajectory on bus/trajectory
    _ros_trajectory(publisher, ["a", "b", "c"], rows)
    items = got.wait(2, what="the second trajectory")
    publisher.close()
    assert items[1].joint_names == ("a", "b", "c") and ros.trajectories == 2


def test_status_is_forwarded_as_json_and_bad_bus_input_is_refused(
    bridge: tuple[zenoh.Session, Ros2Bridge], sdk: ZenohSession
) -> None:
    session, ros = bridge
    got = Collector(probe=lambda m: json.loads(m.data).get("reason") == "probe")
    states = Collector(probe=is_probe_state)
    subs = [
        ROS2Subscriber("/moirs/status", interfaces.STRING, got, qos=LATCHED),
        ROS2Subscriber("/joint_states", interfaces.JOINT_STATE, states),
    ]

    def probe() -> None:  # no model here (no /tf), and no goal for the status to move
        put(session, keys.bus_status(), Status(state="idle", reason="probe", model_id="m0"))
        probe_joint_state(session, ("a",))

    until_heard(probe, got, states, what="/moirs/status and /joint_states")
    before = ros.service.rejected
    put(session, keys.bus_status(), Status(state="idle", reason="ready", model_id="m1"))
    session.put(keys.bus_status(), b"{not json")  # rejected, not forwarded
    session.put(keys.bus_status(), b'{"state": "dancing"}')  # not a bus state
    put(session, keys.bus_status(), Status(state="executing", model_id="m1"))
    session.put(keys.bus_joint_states(), b'{"stamp_ns": 1, "name": ["a"], "position": []}')
    session.put(keys.model_urdf(), b"<robot", encoding=zenoh.Encoding("application/xml"))
    put(session, keys.bus_joint_states(), JointState(5, ("a",), (0.5,), (), ()))
    # a topic's samples come in order: once its last one is here, every one before it is
    got.wait_until(lambda m: json.loads(m.data)["state"] == "executing", what="the last status")
    (state,) = states.wait_until(lambda m: _ns(m.header.stamp) == 5, what="the good joint state")
    wait_for(lambda: ros.service.rejected >= before + 4, 10, "four rejections")
    for sub in subs:
        sub.close()
    assert [json.loads(m.data)["state"] for m in got.items] == ["idle", "executing"]
    assert list(state.position) == [0.5] and len(states.items) == 1
    assert ros._tree is None  # the bad URDF did not replace anything
