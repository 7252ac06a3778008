"""``moirs view``: the live arm in the browser, fed over Zenoh (design.md §3).

The viewer is a Zenoh client with the shape of every moirs service (:mod:`common.fabric.service`):
a liveliness token ``moirs/{robot}/alive/viewer`` and guarded callbacks, so a bad payload is
logged and counted and the page goes on. It listens to:

- ``model/urdf`` (redraws the arm: plug and unplug), ``model/info`` (model id, torque
  margins), ``discovery/sequence`` (the sequence);
- ``bus/joint_states`` (joint motion), ``bus/status`` (bus state);
- ``scene`` (obstacles), ``bus/trajectory`` (the tool trace of the latest plan).

At start it queries the latest URDF, info, sequence and scene. The panel's sliders set a goal,
shown as a ghost; *Plan and execute* asks ``planner/plan`` with ``execute: true`` and draws the
reply's tool trace; *Stop* puts on ``bus/stop``.
"""

from __future__ import annotations

import argparse
import threading
from collections.abc import Callable
from typing import TypeVar

import numpy as np
import viser
import zenoh
from numpy.typing import NDArray

from common.fabric import keys
from common.fabric.cli_types import number
from common.fabric.messages import (
    Goal,
    JointState,
    Message,
    ModelInfo,
    PlanRequest,
    Scene,
    Sequence,
    Status,
    Stop,
    Trajectory,
)
from common.fabric.service import ReplyError, Service, put, request
from viewer.model import ArmModel, order_q, tool_trace
from viewer.panel import Panel
from viewer.scene import ArmScene, start_server

__all__ = ["SERVICE_NAME", "LiveView", "add_arguments", "main"]

SERVICE_NAME = "viewer"
M = TypeVar("M", bound=Message)


def _decoding(
    message_type: type[M], callback: Callable[[M, zenoh.Sample], None]
) -> Callable[[zenoh.Sample], None]:
    """``callback(message, sample)`` as a sample handler that validates the payload first."""

    def handle(sample: zenoh.Sample) -> None:
        callback(message_type.from_json(sample.payload.to_bytes()), sample)

    return handle


class LiveView:
    """The scene and panel of ``service``'s robot, kept up to date from Zenoh."""

    def __init__(
        self, service: Service, server: viser.ViserServer, *, plan_timeout_s: float = 30.0
    ) -> None:
        self.service = service
        self.scene = ArmScene(server)
        self.panel = Panel(server, live=True)
        self.plan_timeout_s = plan_timeout_s
        # One model change or plan drawing at a time: Zenoh runs different subscribers'
        # callbacks concurrently, and a trace must not be drawn on a half-swapped arm.
        self._lock = threading.RLock()
        self._q: NDArray[np.float64] | None = None
        self._info: ModelInfo | None = None
        self._discovered: Sequence | None = None
        self._skipped_names: tuple[str, ...] | None = None
        robot = service.robot
        service.subscribe(keys.model_urdf(robot), self._on_urdf)
        service.subscribe(keys.model_info(robot), self._on_info, ModelInfo)
        service.subscribe(keys.discovery_sequence(robot), self._on_sequence, Sequence)
        service.subscribe(keys.bus_joint_states(robot), self._on_joint_state, JointState)
        service.subscribe(keys.bus_status(robot), self._on_status, Status)
        service.subscribe(keys.scene(robot), self._on_scene, Scene)
        service.subscribe(keys.bus_trajectory(robot), self._on_trajectory, Trajectory)
        # what the bus took, by put or query (the CLI and the planner send queries)
        service.subscribe(keys.bus_accepted(robot), self._on_trajectory, Trajectory)
        self.panel.on_joints(self.scene.set_goal)
        frames = self.panel.joint_frames
        frames.on_update(lambda _event: setattr(self.scene, "show_joint_frames", frames.value))
        assert self.panel.plan_button is not None and self.panel.stop_button is not None
        self.panel.plan_button.on_click(service.guard("plan", lambda _event: self._plan_clicked()))
        self.panel.stop_button.on_click(service.guard("stop", lambda _event: self.stop()))

    # -- start-up --------------------------------------------------------------------------------
    def fetch_latest(self, timeout_s: float = 1.0) -> None:
        """Ask the queryables for what was put before the viewer started (missing is fine)."""
        robot = self.service.robot
        handlers: list[tuple[Callable[[zenoh.Sample], None], zenoh.Handler[zenoh.Reply]]] = [
            (self._on_urdf, self.service.session.get(keys.model_urdf(robot), timeout=timeout_s)),
            (
                _decoding(ModelInfo, self._on_info),
                self.service.session.get(keys.model_info(robot), timeout=timeout_s),
            ),
            (
                _decoding(Sequence, self._on_sequence),
                self.service.session.get(keys.discovery_sequence(robot), timeout=timeout_s),
            ),
            (
                _decoding(Scene, self._on_scene),
                self.service.session.get(keys.scene(robot), timeout=timeout_s),
            ),
            (
                # The bus puts its status only on change: a viewer started later asks.
                _decoding(Status, self._on_status),
                self.service.session.get(keys.bus_status(robot), timeout=timeout_s),
            ),
        ]
        for handle, replies in handlers:
            for reply in replies:
                if reply.ok is not None:
                    self.service.guard("latest value", handle)(reply.ok)
                    break

    # -- model ---------------------------------------------------------------------------------
    def _on_urdf(self, sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.DELETE:
            self._show(None)
            return
        text = sample.payload.to_string()
        current = self.scene.arm
        if current is not None and current.urdf == text:
            return  # the same model again (a query reply racing the put)
        self._show(ArmModel.from_urdf(text))

    def _show(self, arm: ArmModel | None) -> None:
        with self._lock:
            q = (
                self._q
                if arm is not None and self._q is not None and len(self._q) == arm.dof
                else None
            )
            if arm is not None and q is None:
                self._q = None
            self.scene.show_model(arm, q)
            self.panel.set_joints(arm, q)
            self._refresh_identity()
            text = f"model: {arm.robot_name}, {arm.dof} joints" if arm else "no model"
            self.panel.say(text)
            self.service.log.info("%s", text)

    def _on_info(self, info: ModelInfo, _sample: zenoh.Sample) -> None:
        self._info = info
        self._refresh_identity()

    def _on_sequence(self, message: Sequence, _sample: zenoh.Sample) -> None:
        self._discovered = message
        self._refresh_identity()

    def _describes_shown_arm(self, sequence: str | None) -> bool:
        # After a plug the info and discovery of the old chain may still be the latest, or the
        # new ones may come before the URDF: trust a message whose sequence is the arm's.
        arm = self.scene.arm
        return arm is None or arm.sequence is None or sequence is None or sequence == arm.sequence

    @property
    def model_id(self) -> str | None:
        """The model id of the arm shown, from the model info or discovery; None if unknown."""
        if self._info is not None and self._describes_shown_arm(self._info.sequence):
            return self._info.model_id
        if self._discovered is not None and self._describes_shown_arm(self._discovered.sequence):
            return self._discovered.model_id
        return None

    def _refresh_identity(self) -> None:
        arm = self.scene.arm
        sequence = arm.sequence if arm is not None else None
        if sequence is None and self._discovered is not None:
            sequence = self._discovered.sequence
        info = self._info
        current = info is not None and self._describes_shown_arm(info.sequence)
        self.panel.set_identity(sequence, self.model_id)
        self.panel.set_info(info if current else None)

    # -- bus -----------------------------------------------------------------------------------
    def _on_joint_state(self, state: JointState, _sample: zenoh.Sample) -> None:
        arm = self.scene.arm
        if arm is None:
            return
        if not set(arm.joint_names) <= set(state.name):
            # Normal for a moment after a plug or unplug, while the bus still drives the old
            # chain: not a bad payload, and at the feedback rate a warning each would flood.
            if state.name != self._skipped_names:
                self._skipped_names = state.name
                self.service.log.info(
                    "joint states for %s do not match %s's joints %s: not drawn",
                    list(state.name),
                    arm.robot_name,
                    list(arm.joint_names),
                )
            return
        self._skipped_names = None
        q = order_q(arm, state.name, state.position)
        with self._lock:
            # The model may have changed since ``arm`` was read: then these angles are for
            # the old arm, and the next state (matched to the new one) is drawn instead.
            if self.scene.set_q(q, arm):
                self._q = q

    def _on_status(self, status: Status, _sample: zenoh.Sample) -> None:
        self.panel.set_status(status)

    # -- scene and plans -----------------------------------------------------------------------
    def _on_scene(self, scene: Scene, _sample: zenoh.Sample) -> None:
        self.scene.show_obstacles(scene.obstacles)

    def _on_trajectory(self, trajectory: Trajectory, _sample: zenoh.Sample) -> None:
        self.show_plan(trajectory)

    def show_plan(self, trajectory: Trajectory) -> bool:
        """Draw the tool trace of ``trajectory``; False (and a note) if it is for another model."""
        with self._lock:
            return self._show_plan(trajectory)

    def _show_plan(self, trajectory: Trajectory) -> bool:
        arm = self.scene.arm
        if arm is None:
            return False
        current = self.model_id
        if current is not None and trajectory.model_id != current:
            self.panel.say(
                f"trajectory for model `{trajectory.model_id}`, not the current "
                f"`{current}`: not drawn"
            )
            return False
        if not set(arm.joint_names) <= set(trajectory.joint_names):
            # A trajectory of the chain before a plug, with no model id to tell: not an error.
            self.panel.say(
                f"trajectory for joints {list(trajectory.joint_names)}, not the arm's "
                f"{list(arm.joint_names)}: not drawn"
            )
            return False
        qs = [order_q(arm, trajectory.joint_names, p.q) for p in trajectory.points]
        self.scene.show_trace(tool_trace(arm, qs))
        duration_s = trajectory.points[-1].t
        self.panel.say(f"plan: {len(qs)} points, {duration_s:.2f} s")
        return True

    def plan(self) -> Trajectory | None:
        """Ask the planner to reach the sliders' goal and execute it; None if it refused."""
        goal = Goal(joints=tuple(float(x) for x in self.panel.slider_q()))
        self.panel.say("planning...")
        try:
            trajectory = request(
                self.service.session,
                keys.planner_plan(self.service.robot),
                Trajectory,
                PlanRequest(goal=goal, execute=True),
                timeout_s=self.plan_timeout_s,
            )
        except ReplyError as exc:
            self.panel.say(f"plan failed: {exc}")
            return None
        self.show_plan(trajectory)
        return trajectory

    def _plan_clicked(self) -> None:
        self.plan()

    def stop(self) -> None:
        put(self.service.session, keys.bus_stop(self.service.robot), Stop(reason="viewer"))
        self.panel.say("stop sent")

    def close(self) -> None:
        self.scene.close()


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--port",
        type=number("port", minimum=0, maximum=65535, integer=True),
        default=8080,
        help="HTTP port on 127.0.0.1 (default: 8080; 0 picks a free one)",
    )


def main(conf: zenoh.Config, args: argparse.Namespace) -> int:
    """Serve the live view of ``args.robot`` on ``127.0.0.1:args.port`` until stopped."""
    with zenoh.open(conf) as session, Service(session, args.robot, SERVICE_NAME) as service:
        server = start_server(args.port)
        view = LiveView(service, server)
        try:
            view.fetch_latest()
            print(f"moirs view: http://127.0.0.1:{server.get_port()}/", flush=True)
            service.wait()
        finally:
            view.close()
            server.stop()
    return 0
