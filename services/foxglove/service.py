"""``moirs foxglove``: the live system over Foxglove's WebSocket protocol, via foxglove-sdk.

Connect Foxglove to ``ws://127.0.0.1:8765`` (the default ``--host``/``--port``) and load
``services/foxglove/layouts/moirs.json``. Channels (JSON, with JSON Schemas):

- ``moirs/{robot}/foxglove/transforms`` (``foxglove.FrameTransforms``): every link, fixed and
  moving, with each joint state, so a client that joins late has the whole tree at once;
- ``moirs/{robot}/foxglove/arm`` and ``.../obstacles`` (``foxglove.SceneUpdate``): the parts
  and the scene, on every change and again every ``--scene-period`` seconds for late joiners;
- ``moirs/{robot}/bus/joint_states`` and ``.../bus/status``: the moirs messages as they are,
  with moirs' JSON Schemas (for plots and the raw message panel).

Clients connect through :class:`~services.foxglove.shim.SubprotocolRelay`, which accepts the
subprotocols ``foxglove.sdk.v1`` and ``foxglove.websocket.v1`` (the sdk alone refuses the
latter, which Foxglove's reference client and Lichtblick offer).

A sample that does not translate is logged and counted (``Service.rejected``); the server
goes on.
"""

from __future__ import annotations

import argparse
import threading
import time

import foxglove
import zenoh

from common.fabric import keys
from common.fabric.cli_types import number
from common.fabric.messages import JointState, Status
from common.fabric.service import Service
from common.fabric.validation import schema_bytes as moirs_schema_bytes
from services.foxglove.messages import FoxgloveMessage, FoxgloveTranslator, schema_bytes
from services.foxglove.shim import SubprotocolRelay

__all__ = ["DEFAULT_HOST", "DEFAULT_PORT", "FoxgloveServer", "add_arguments", "main"]

SERVICE_NAME = "foxglove"
DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8765


class FoxgloveServer:
    """A foxglove-sdk WebSocket server fed from one robot's keys on a running :class:`Service`."""

    def __init__(
        self,
        service: Service,
        *,
        host: str = DEFAULT_HOST,
        port: int = DEFAULT_PORT,
        scene_period_s: float = 1.0,
    ) -> None:
        self.service = service
        robot = service.robot
        self.translator = FoxgloveTranslator(robot, with_static=True)
        self._context = foxglove.Context()
        self._channels: dict[str, foxglove.Channel] = {}
        self._lock = threading.Lock()
        # The sdk's server listens on loopback only; clients reach it through the relay,
        # which accepts the subprotocol name Foxglove's reference client and Lichtblick offer.
        self.server = foxglove.start_server(
            name=f"moirs {robot}", host="127.0.0.1", port=0, context=self._context
        )
        try:
            self.relay = SubprotocolRelay(host, port, self.server.port)
        except BaseException:
            self.server.stop()
            raise
        self.port = self.relay.port
        # Advertised at once, so a client sees every channel before the first model.
        for topic, schema in (
            (self.translator.transforms_topic, "foxglove.FrameTransforms"),
            (self.translator.arm_topic, "foxglove.SceneUpdate"),
            (self.translator.obstacles_topic, "foxglove.SceneUpdate"),
        ):
            self._channel(topic, schema, schema_bytes(schema))
        for key, message_type in (
            (keys.bus_joint_states(robot), JointState),
            (keys.bus_status(robot), Status),
        ):
            self._channel(key, message_type.title(), moirs_schema_bytes(message_type.SCHEMA))
            service.subscribe(key, self._forward)
        for key in (keys.model_urdf(robot), keys.scene(robot), keys.bus_joint_states(robot)):
            service.subscribe(key, self._translate)
        self._period = scene_period_s
        self._thread = threading.Thread(target=self._repeat_scenes, daemon=True, name="fg-scene")

    def _channel(self, topic: str, schema_name: str, schema: bytes) -> foxglove.Channel:
        with self._lock:
            channel = self._channels.get(topic)
            if channel is None:
                channel = foxglove.Channel(
                    topic,
                    schema=foxglove.Schema(name=schema_name, encoding="jsonschema", data=schema),
                    message_encoding="json",
                    context=self._context,
                )
                self._channels[topic] = channel
            return channel

    def start(self) -> FoxgloveServer:
        for key in (keys.model_urdf(self.service.robot), keys.scene(self.service.robot)):
            for reply in self.service.session.get(key, timeout=2.0):
                if reply.ok is not None:
                    self.service.guard(f"latest {key}", self._translate)(reply.ok)
        self._thread.start()
        return self

    def close(self) -> None:
        self.service.stop_event.set()
        self.relay.close()
        self.server.stop()

    def _log(self, messages: list[FoxgloveMessage], log_time_ns: int) -> None:
        for message in messages:
            self._channels[message.topic].log(message.to_json(), log_time=log_time_ns)

    def _translate(self, sample: zenoh.Sample) -> None:
        if sample.kind != zenoh.SampleKind.PUT:
            return
        now = time.time_ns()
        messages = self.translator.translate(str(sample.key_expr), sample.payload.to_bytes(), now)
        self._log(messages, now)

    def _forward(self, sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            self._channels[str(sample.key_expr)].log(
                sample.payload.to_bytes(), log_time=time.time_ns()
            )

    def _repeat_scenes(self) -> None:
        repeat = self.service.guard("scene repeat", self._log_latest)
        while not self.service.stop_event.wait(self._period):
            repeat(time.time_ns())

    def _log_latest(self, now_ns: int) -> None:
        self._log(self.translator.latest(now_ns), now_ns)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("Foxglove")
    group.add_argument(
        "--host",
        default=DEFAULT_HOST,
        help=f"address the WebSocket server binds to (default: {DEFAULT_HOST}, this machine only)",
    )
    group.add_argument(
        "--port",
        type=number("WebSocket port", "", minimum=0, maximum=65535, integer=True),
        default=DEFAULT_PORT,
        help=f"WebSocket port; 0 picks a free one (default: {DEFAULT_PORT})",
    )
    group.add_argument(
        "--scene-period",
        type=number("scene period", "s", minimum=0, exclusive_minimum=True),
        default=1.0,
        metavar="S",
        help="send the arm and obstacle scenes again this often, for late clients (default: 1 s)",
    )


def main(conf: zenoh.Config, args: argparse.Namespace) -> int:
    with zenoh.open(conf) as session, Service(session, args.robot, SERVICE_NAME) as svc:
        server = FoxgloveServer(
            svc, host=args.host, port=args.port, scene_period_s=args.scene_period
        )
        try:
            server.start()
            svc.log.info("Foxglove WebSocket on ws://%s:%d", args.host, server.port)
            svc.wait()
        finally:
            server.close()
    return 0
