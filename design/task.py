"""The task's targets from a scene file: named positions, optionally with an orientation.

A scene target is ``{"name": ..., "position": [x, y, z]}`` (docs/scene.md); for a 6-DoF
design it may add ``"orientation": [x, y, z, w]``, the tool's orientation as a unit
quaternion, which makes it a full pose target.

Everything moirs plans in is the arm's base frame. A scene drawn in a cell's own frame, with
the arm's base somewhere in it, is brought into the base frame by :func:`scene_in_base`.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pinocchio as pin

from common.fabric.exceptions import MessageError
from common.fabric.messages import Obstacle, Pose, Scene
from common.model.scene import scene_targets
from design.evaluate import Target

__all__ = ["base_pose", "scene_in_base", "task_targets"]


def task_targets(scene: Scene, names: Sequence[str] | None = None) -> tuple[Target, ...]:
    """The named targets in the order given (default: the scene's order)."""
    positions = scene_targets(scene)
    if not positions:
        raise MessageError('the scene has no targets: add a "targets" list (docs/scene.md)')
    raw = {t["name"]: t for t in scene.extra.get("targets", [])}
    chosen = list(positions) if names is None else list(names)
    unknown = [n for n in chosen if n not in positions]
    if unknown or not chosen:
        raise MessageError(
            f"targets {unknown or chosen!r} are not in the scene: "
            f"expected names from {list(positions)}"
        )
    out = []
    for name in dict.fromkeys(chosen):
        rotation = None
        if (quat := raw[name].get("orientation")) is not None:
            q = np.asarray(quat, dtype=float)
            if q.shape != (4,) or not np.all(np.isfinite(q)) or np.linalg.norm(q) < 1e-9:
                raise MessageError(
                    f"target {name!r}: orientation must be a quaternion [x, y, z, w], got {quat!r}"
                )
            x, y, z, w = q / np.linalg.norm(q)
            rotation = pin.Quaternion(w, x, y, z).matrix()
        out.append(Target(name, positions[name], rotation))
    return tuple(out)


def base_pose(values: Sequence[float]) -> pin.SE3:
    """The arm's base in the scene's frame from ``x, y, z`` (metres) and an optional yaw about
    the scene's z (degrees): the base stands upright, as the modules are mounted."""
    v = [float(x) for x in values]
    if len(v) not in (3, 4) or not all(np.isfinite(v)):
        raise MessageError(f"--base takes X,Y,Z[,YAW_DEG], finite; got {list(values)!r}")
    yaw = np.radians(v[3]) if len(v) == 4 else 0.0
    rotation = pin.utils.rpyToMatrix(0.0, 0.0, yaw)
    return pin.SE3(rotation, np.array(v[:3]))


def _in_base(world_base: pin.SE3, position: Sequence[float], quat: Sequence[float]) -> pin.SE3:
    x, y, z, w = (float(c) for c in quat)
    placement = pin.SE3(pin.Quaternion(w, x, y, z).normalized().matrix(), np.array(position))
    return world_base.actInv(placement)


def _xyzw(rotation: np.ndarray) -> list[float]:
    q = pin.Quaternion(rotation)
    return [float(q.x), float(q.y), float(q.z), float(q.w)]


def scene_in_base(scene: Scene, world_base: pin.SE3) -> Scene:
    """``scene`` (obstacles and targets in the cell's frame) in the frame of an arm whose base
    stands at ``world_base`` in that cell."""
    obstacles = []
    for o in scene.obstacles:
        m = _in_base(world_base, o.pose.position, o.pose.orientation)
        pose = Pose(tuple(m.translation.tolist()), tuple(_xyzw(m.rotation)))  # type: ignore[arg-type]
        obstacles.append(Obstacle(o.name, o.shape, pose, o.size, o.radius, o.length))
    targets = []
    for raw in scene.extra.get("targets", []):
        item = dict(raw)
        if isinstance(item.get("position"), list | tuple):
            quat = item.get("orientation") or (0.0, 0.0, 0.0, 1.0)
            m = _in_base(world_base, item["position"], quat)
            item["position"] = m.translation.tolist()
            if "orientation" in item:
                item["orientation"] = _xyzw(m.rotation)
        targets.append(item)
    extra = {**scene.extra, "targets": targets} if "targets" in scene.extra else scene.extra
    return Scene(tuple(obstacles), scene.frame, extra=extra)
