"""The 3-D scene of one arm in a viser server: the arm, a goal ghost, obstacles, a tool trace.

:class:`ArmScene` is fed by its owner (the Zenoh client of :mod:`viewer.live`, or the sliders
of :mod:`viewer.static`) and may be called from any thread. Joint angles can arrive at the
bus's feedback rate (hundreds per second) while each redraw sends one message per URDF joint
to every browser, so :meth:`ArmScene.set_q` only records the latest angles and a draw thread
applies them at most ``DRAW_RATE_HZ`` times a second.

Scene tree: ``/arm`` (the arm), ``/goal`` (translucent goal ghost), ``/frames`` (joint frame
axes), ``/obstacles/{i}``, ``/trace`` (the tool's path of the latest plan), ``/floor``.
"""

from __future__ import annotations

import threading
from collections.abc import Sequence as Seq

import numpy as np
import trimesh
import viser
from numpy.typing import ArrayLike, NDArray
from viser.extras import ViserUrdf

from common.fabric.messages import Obstacle
from viewer.model import ArmModel, joint_frames, tool_trace
from viewer.render import load_urdf

__all__ = ["DRAW_RATE_HZ", "ArmScene", "obstacle_mesh", "start_server"]

DRAW_RATE_HZ = 30.0
_GOAL_RGBA = (0.30, 0.55, 1.0, 0.35)
_OBSTACLE_RGB = (214, 84, 64)
_TRACE_RGB = (34, 160, 84)


def obstacle_mesh(obstacle: Obstacle) -> trimesh.Trimesh:
    """The obstacle's mesh in its own frame (a cylinder's length along z, as the schema says)."""
    if obstacle.shape == "box":
        assert obstacle.size is not None  # the scene schema requires it
        return trimesh.creation.box(extents=obstacle.size)
    if obstacle.shape == "cylinder":
        assert obstacle.radius is not None and obstacle.length is not None
        return trimesh.creation.cylinder(
            radius=obstacle.radius, height=obstacle.length, sections=32
        )
    assert obstacle.radius is not None
    return trimesh.creation.icosphere(subdivisions=2, radius=obstacle.radius)


class ArmScene:
    """One arm's 3-D scene in ``server``; ``close`` stops its draw thread."""

    def __init__(self, server: viser.ViserServer) -> None:
        self.server = server
        self._lock = threading.RLock()
        self._arm: ArmModel | None = None
        self._view: ViserUrdf | None = None
        self._ghost: ViserUrdf | None = None
        self._root: viser.FrameHandle | None = None
        self._ghost_root: viser.FrameHandle | None = None
        self._shown_links: tuple[str, ...] = ()
        self._q_rad = np.zeros(0)
        self._pending: NDArray[np.float64] | None = None
        self._frames: viser.BatchedAxesHandle | None = None
        self._show_frames = False
        self._frame_positions_m: NDArray[np.float64] | None = None
        self._obstacles: list[viser.MeshHandle] = []
        self._obstacle_names: tuple[str, ...] = ()
        self._trace: list[viser.SceneNodeHandle] = []
        self._trace_m: NDArray[np.float64] | None = None
        self._stop = threading.Event()
        server.scene.set_up_direction("+z")
        server.scene.add_grid("/floor", width=2.0, height=2.0, cell_size=0.1, section_size=0.5)
        self._thread = threading.Thread(target=self._draw_loop, name="viewer-draw", daemon=True)
        self._thread.start()

    # -- what is shown (for the panel and for tests) -----------------------------------------
    @property
    def arm(self) -> ArmModel | None:
        return self._arm

    @property
    def shown_links(self) -> tuple[str, ...]:
        """URDF links that have geometry in the scene now."""
        return self._shown_links

    @property
    def q_rad(self) -> NDArray[np.float64]:
        """The joint angles drawn last (rad)."""
        return self._q_rad.copy()

    @property
    def joint_frame_positions_m(self) -> NDArray[np.float64] | None:
        """Origins (n, 3) in metres of the joint frame axes drawn now, or None when hidden."""
        return None if self._frame_positions_m is None else self._frame_positions_m.copy()

    @property
    def obstacle_names(self) -> tuple[str, ...]:
        return self._obstacle_names

    @property
    def trace_m(self) -> NDArray[np.float64] | None:
        """The tool trace drawn now, (m, 3) in metres, or None."""
        return None if self._trace_m is None else self._trace_m.copy()

    # -- the arm -------------------------------------------------------------------------------
    def show_model(self, arm: ArmModel | None, q: ArrayLike | None = None) -> None:
        """Replace the arm (None: show none); drops the goal ghost and the trace."""
        with self._lock:
            self._remove_arm()
            self._pending = None
            self.show_trace(None)
            links: tuple[str, ...] = ()
            if arm is not None:
                urdf = load_urdf(arm.urdf)
                graph = urdf.scene.graph
                links = tuple(
                    dict.fromkeys(graph.transforms.parents[node] for node in graph.nodes_geometry)
                )
                self._root = self.server.scene.add_frame("/arm", show_axes=False)
                self._view = ViserUrdf(self.server, urdf, root_node_name="/arm")
                self._frame_camera(arm)
            q_rad = np.zeros(0 if arm is None else arm.dof)
            if arm is not None and q is not None:
                q_rad = np.asarray(q, dtype=float).reshape(-1)
            if self._view is not None:
                self._view.update_cfg(q_rad)
            # The arm last, so that a reader who sees the new arm sees its links and angles.
            self._shown_links = links
            self._q_rad = q_rad
            self._arm = arm
            self._draw_frames()

    def set_q(self, q: ArrayLike, arm: ArmModel | None = None) -> bool:
        """Draw the arm at ``q`` (rad, the arm's joint order) on the next tick.

        ``arm`` is the model ``q`` was computed for: when the model has changed since (a
        plug or unplug racing the joint states), ``q`` is dropped and False returned, because
        that is a normal moment of a model change, not an error.
        """
        with self._lock:
            if self._arm is None or (arm is not None and arm is not self._arm):
                return False
            q_rad = np.asarray(q, dtype=float).reshape(-1)
            if q_rad.shape != (self._arm.dof,):
                raise ValueError(f"expected {self._arm.dof} joint angles, got {q_rad.size}")
            self._pending = q_rad
            return True

    def set_goal(self, q: ArrayLike | None) -> None:
        """Show a translucent ghost of the arm at the goal ``q`` (None: hide it)."""
        with self._lock:
            if self._arm is None:
                return
            if q is None:
                self._remove_ghost()
                return
            q_rad = np.asarray(q, dtype=float).reshape(-1)
            if q_rad.shape != (self._arm.dof,):
                return  # a slider of the arm shown before a model change: nothing to show
            if self._ghost is None:
                self._ghost_root = self.server.scene.add_frame("/goal", show_axes=False)
                self._ghost = ViserUrdf(
                    self.server,
                    load_urdf(self._arm.urdf),
                    root_node_name="/goal",
                    mesh_color_override=_GOAL_RGBA,
                )
            self._ghost.update_cfg(q_rad)

    @property
    def show_joint_frames(self) -> bool:
        return self._show_frames

    @show_joint_frames.setter
    def show_joint_frames(self, visible: bool) -> None:
        with self._lock:
            self._show_frames = bool(visible)
            self._draw_frames()

    # -- scene and plan ------------------------------------------------------------------------
    def show_obstacles(self, obstacles: Seq[Obstacle]) -> None:
        """Replace the obstacles (poses in the base frame, quaternions x, y, z, w)."""
        with self._lock:
            for handle in self._obstacles:
                handle.remove()
            self._obstacles = []
            for i, obstacle in enumerate(obstacles):
                mesh = obstacle_mesh(obstacle)
                x, y, z, w = obstacle.pose.orientation
                self._obstacles.append(
                    self.server.scene.add_mesh_simple(
                        f"/obstacles/{i}",
                        mesh.vertices,
                        mesh.faces,
                        color=_OBSTACLE_RGB,
                        opacity=0.7,
                        position=obstacle.pose.position,
                        wxyz=(w, x, y, z),
                    )
                )
            self._obstacle_names = tuple(o.name for o in obstacles)

    def show_trace(self, points_m: ArrayLike | None) -> None:
        """Draw the tool's path (m, 3) in metres, with a marker at its end (None: remove it)."""
        with self._lock:
            for handle in self._trace:
                handle.remove()
            self._trace = []
            self._trace_m = None
            if points_m is None:
                return
            points = np.asarray(points_m, dtype=float).reshape(-1, 3)
            if len(points) == 0:
                return
            if len(points) > 1:
                segments = np.stack([points[:-1], points[1:]], axis=1)
                self._trace.append(
                    self.server.scene.add_line_segments(
                        "/trace/path", segments, _TRACE_RGB, thickness=0.004
                    )
                )
            self._trace.append(
                self.server.scene.add_icosphere(
                    "/trace/end", radius=0.012, color=_TRACE_RGB, position=tuple(points[-1])
                )
            )
            self._trace_m = points

    # -- drawing -------------------------------------------------------------------------------
    def _remove_ghost(self) -> None:
        # Removing the root frame removes its subtree; ViserUrdf.remove() would remove every
        # node again after its parent and warn about each.
        if self._ghost_root is not None:
            self._ghost_root.remove()
        self._ghost_root, self._ghost = None, None

    def _remove_arm(self) -> None:
        self._remove_ghost()
        if self._root is not None:
            self._root.remove()
        self._root, self._view = None, None

    def _apply(self, q_rad: NDArray[np.float64]) -> None:
        assert self._view is not None
        self._view.update_cfg(q_rad)
        self._q_rad = q_rad
        self._draw_frames()

    def _draw_frames(self) -> None:
        if self._frames is not None:
            self._frames.remove()
            self._frames = None
        self._frame_positions_m = None
        if not self._show_frames or self._arm is None or self._arm.dof == 0:
            return
        positions, wxyz = joint_frames(self._arm, self._q_rad)
        self._frame_positions_m = positions
        self._frames = self.server.scene.add_batched_axes(
            "/frames",
            batched_wxyzs=wxyz,
            batched_positions=positions,
            axes_length=0.06,
            axes_radius=0.003,
        )

    def _frame_camera(self, arm: ArmModel) -> None:
        # Where a new browser tab looks first: at the arm's zero pose from the front right.
        q0 = np.zeros(arm.dof)
        positions, _ = joint_frames(arm, q0)
        points = np.vstack([np.zeros(3), positions])
        if arm.tool_frame_id is not None:
            points = np.vstack([points, tool_trace(arm, [q0])])
        centre = (points.min(axis=0) + points.max(axis=0)) / 2.0
        size = max(float(np.ptp(points, axis=0).max()), 0.3)
        self.server.initial_camera.look_at = tuple(centre)
        self.server.initial_camera.position = tuple(centre + size * np.array([1.1, -1.6, 0.8]))

    def _draw_loop(self) -> None:
        while not self._stop.wait(1.0 / DRAW_RATE_HZ):
            with self._lock:
                pending, self._pending = self._pending, None
                if pending is not None and self._view is not None:
                    self._apply(pending)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)


def start_server(port: int = 8080) -> viser.ViserServer:
    """A viser server on ``127.0.0.1:port`` (0: any free port); see ``get_port()``.

    Loopback only, on purpose: the page controls the arm. viser moves to the next port when
    ``port`` is taken, so callers should report ``get_port()``.
    """
    if isinstance(port, bool) or not isinstance(port, int) or not 0 <= port <= 65535:
        raise ValueError(f"port must be an integer in 0..65535, got {port!r}")
    server = viser.ViserServer(host="127.0.0.1", port=port, label="moirs", verbose=False)
    # A page may ask for a share URL, which opens a tunnel off this machine: never.
    server.request_share_url = lambda verbose=True: None  # type: ignore[method-assign]
    return server
