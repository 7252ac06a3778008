"""``moirs ros2``: the arm as ROS 2 topics in rmw_zenoh's wire format, on the moirs router.

Out (node ``/moirs_bridge``, domain ``--domain``):

| topic | type | QoS | from |
|---|---|---|---|
| ``/joint_states`` | ``sensor_msgs/msg/JointState`` | reliable, volatile | ``bus/joint_states`` |
| ``/tf`` | ``tf2_msgs/msg/TFMessage`` | reliable, volatile | moving joints, every joint state |
| ``/tf_static`` | ``tf2_msgs/msg/TFMessage`` | transient local | fixed joints of ``model/urdf`` |
| ``/robot_description`` | ``std_msgs/msg/String`` | transient local | ``model/urdf`` |
| ``/moirs/status`` | ``std_msgs/msg/String`` (JSON) | transient local | ``bus/status`` |

In: ``/moirs/joint_trajectory`` (``trajectory_msgs/msg/JointTrajectory``) becomes a
``moirs.Trajectory`` put on ``bus/trajectory``, so the actuator bus applies exactly the checks
it applies to any trajectory there (model id, joint names, limits, start tolerance) and
reports a refusal on ``bus/status``, which reaches ``/moirs/status``.

Action: ``/moirs/follow_joint_trajectory`` (``control_msgs/action/FollowJointTrajectory``,
what MoveIt 2 executes with; :mod:`services.ros2_bridge.action`).
"""

from __future__ import annotations

import argparse
import threading
import time
from typing import Any

import zenoh

from common.fabric import keys
from common.fabric.cli_types import number
from common.fabric.exceptions import MessageError
from common.fabric.messages import ModelInfo, Status
from common.fabric.service import Service, put
from services.ros2_bridge import convert, interfaces
from services.ros2_bridge.action import ACTION_NAME, FollowJointTrajectoryServer
from services.ros2_bridge.frames import LinkTree, joint_transforms, link_tree, static_transforms
from services.ros2_bridge.rmw import LATCHED, MAX_DOMAIN, RosNode

__all__ = ["NODE_NAME", "Ros2Bridge", "add_arguments", "bridge_config", "main"]

SERVICE_NAME = "ros2"
NODE_NAME = "moirs_bridge"


class Ros2Bridge:
    """The bridge's publishers, subscribers and latest model, on a running :class:`Service`."""

    def __init__(
        self,
        service: Service,
        *,
        domain: int = 0,
        node_name: str = NODE_NAME,
        action_name: str = ACTION_NAME,
    ) -> None:
        self.service = service
        robot = service.robot
        self.node = RosNode(
            service.session,
            node_name,
            domain=domain,
            guard=lambda f: service.guard("ROS 2 sample", f),
        )
        self._tree: LinkTree | None = None
        self._info: ModelInfo | None = None
        self._lock = threading.Lock()
        self.joint_states = self.node.publisher("/joint_states", interfaces.JOINT_STATE)
        self.tf = self.node.publisher("/tf", interfaces.TF_MESSAGE)
        self.tf_static = self.node.publisher("/tf_static", interfaces.TF_MESSAGE, LATCHED)
        self.description = self.node.publisher("/robot_description", interfaces.STRING, LATCHED)
        self.status = self.node.publisher("/moirs/status", interfaces.STRING, LATCHED)
        self.node.subscriber(
            "/moirs/joint_trajectory", interfaces.JOINT_TRAJECTORY, self._on_ros_trajectory
        )
        self.action = FollowJointTrajectoryServer(service, self.node, self._model, action_name)
        # decoded by convert.decode_joint_state: the schema pass would double the latency
        service.subscribe(keys.bus_joint_states(robot), self._on_joint_state)
        service.subscribe(keys.model_urdf(robot), self._on_urdf)
        service.subscribe(keys.model_info(robot), self._on_info, ModelInfo)
        service.subscribe(keys.bus_status(robot), self._on_status)
        self.forwarded = 0  # joint states published on /joint_states
        self.trajectories = 0  # JointTrajectory messages put on bus/trajectory

    def fetch_latest(self) -> None:
        """Ask modelgen and the bus for what they published before the bridge started."""
        robot = self.service.robot
        handlers = {
            keys.model_urdf(robot): self._on_urdf,
            keys.model_info(robot): self._on_info_sample,
            keys.bus_status(robot): self._on_status,
        }
        # the model in one query (modelgen answers model/* from one snapshot), then the bus
        for query in (keys.model_all(robot), keys.bus_status(robot)):
            for reply in self.service.session.get(query, timeout=2.0):
                if reply.ok is None:
                    continue
                key = str(reply.ok.key_expr)
                if key in handlers:
                    self.service.guard(f"latest {key}", handlers[key])(reply.ok)

    def close(self) -> None:
        self.action.close()
        self.node.close()

    def _model(self) -> ModelInfo | None:
        with self._lock:
            return self._info

    # -- moirs -> ROS 2 -------------------------------------------------------------------------
    def _on_joint_state(self, sample: zenoh.Sample) -> None:
        if sample.kind != zenoh.SampleKind.PUT:
            return
        message = convert.decode_joint_state(sample.payload.to_bytes())
        # /joint_states first: it is the latency-critical one.
        self.joint_states.publish(convert.joint_state(message))
        self.forwarded += 1
        self.action.on_joint_state(message)
        tree = self._tree
        if tree is not None:
            positions = dict(zip(message.name, message.position, strict=True))
            transforms = joint_transforms(tree, positions)
            self.tf.publish(convert.tf_message(transforms, message.stamp_ns))

    def _on_urdf(self, sample: zenoh.Sample) -> None:
        if sample.kind != zenoh.SampleKind.PUT:
            return
        urdf = sample.payload.to_bytes().decode()
        tree = link_tree(urdf)
        self._tree = tree
        self.description.publish(convert.string(urdf))
        self.tf_static.publish(convert.tf_message(static_transforms(tree), time.time_ns()))
        self.service.log.info("model %s: %d links on /tf", tree.robot_name, len(tree.links))

    def _on_info_sample(self, sample: zenoh.Sample) -> None:
        self._on_info(ModelInfo.from_json(sample.payload.to_bytes()), sample)

    def _on_info(self, message: ModelInfo, _sample: zenoh.Sample) -> None:
        with self._lock:
            self._info = message

    def _on_status(self, sample: zenoh.Sample) -> None:
        if sample.kind != zenoh.SampleKind.PUT:
            return
        text = sample.payload.to_bytes().decode()
        status = Status.from_json(text)  # forward only what the bus contract allows
        self.status.publish(convert.string(text))
        self.action.on_bus_status(status)

    # -- ROS 2 -> moirs -------------------------------------------------------------------------
    def _on_ros_trajectory(self, message: Any, _sample: zenoh.Sample) -> None:
        with self._lock:
            info = self._info
        if info is None:
            raise MessageError("JointTrajectory on /moirs/joint_trajectory before any model/info")
        trajectory = convert.trajectory(message, info.model_id, info.joint_names)
        put(self.service.session, keys.bus_trajectory(self.service.robot), trajectory)
        self.trajectories += 1
        self.service.log.info(
            "JointTrajectory of %d points -> %s",
            len(trajectory.points),
            keys.bus_trajectory(self.service.robot),
        )


def bridge_config(conf: zenoh.Config) -> zenoh.Config:
    """``conf`` with timestamping on, as rmw_zenoh's own sessions have it.

    A transient-local publisher is an advanced publisher with a cache, and Zenoh orders
    its cached samples by timestamp.
    """
    conf.insert_json5("timestamping/enabled", "true")
    return conf


def add_arguments(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("ROS 2")
    group.add_argument(
        "--domain",
        type=number("ROS 2 domain id", "", minimum=0, maximum=MAX_DOMAIN, integer=True),
        default=0,
        metavar="N",
        help=f"ROS_DOMAIN_ID of the topics, 0..{MAX_DOMAIN} (default: 0)",
    )
    group.add_argument(
        "--node-name",
        default=NODE_NAME,
        metavar="NAME",
        help=f"the ROS 2 node name in the graph (default: {NODE_NAME})",
    )


def main(conf: zenoh.Config, args: argparse.Namespace) -> int:
    with (
        zenoh.open(bridge_config(conf)) as session,
        Service(session, args.robot, SERVICE_NAME) as svc,
    ):
        bridge = Ros2Bridge(svc, domain=args.domain, node_name=args.node_name)
        try:
            bridge.fetch_latest()
            svc.log.info("ROS 2 topics on domain %d as /%s", args.domain, args.node_name)
            svc.wait()
        finally:
            bridge.close()
    return 0
