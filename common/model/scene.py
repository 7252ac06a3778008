"""Scenes: obstacles around the arm, as :class:`common.fabric.messages.Scene` carries them.

The message dataclasses (``Scene``, ``Obstacle``, ``Pose``) and the JSON Schema
(``common/fabric/schemas/scene.json``) belong to :mod:`common.fabric.messages`; this module adds
what a
planner or a client needs on top: loading scene files, the coal shape and placement of an
obstacle, and the named target points a scene file may carry.

A scene file is a ``Scene`` JSON object. It may add ``"targets"``, a list of
``{"name": ..., "position": [x, y, z]}`` points of interest in the base frame (the plant
positions of the farm cell); receivers that do not know the field pass it on unchanged::

    scene = farm_cell_scene()
    targets = scene_targets(scene)            # {"plant_1": array([x, y, z]), ...}
    shape, oMo = obstacle_geometry(scene.obstacles[0])
"""

from __future__ import annotations

from collections.abc import Mapping
from importlib import resources
from pathlib import Path
from typing import Any

import coal
import numpy as np
import pinocchio as pin
from numpy.typing import NDArray

from common.fabric.exceptions import MessageError
from common.fabric.messages import Obstacle, Pose, Scene

__all__ = [
    "FARM_CELL",
    "farm_cell_scene",
    "load_scene",
    "obstacle_geometry",
    "pose_to_se3",
    "scene_targets",
]

#: name of the example vertical-farm cell shipped in ``common/model/scenes/``
FARM_CELL = "farm_cell"


def load_scene(path: str | Path) -> Scene:
    """Read and validate a scene JSON file; raises :class:`MessageError` naming the file."""
    p = Path(path)
    try:
        text = p.read_bytes()
    except OSError as exc:
        raise MessageError(f"cannot read scene file {str(p)!r}: {exc.strerror}") from None
    try:
        return Scene.from_json(text)
    except MessageError as exc:
        raise MessageError(f"scene file {str(p)!r}: {exc}") from None


def farm_cell_scene() -> Scene:
    """The example vertical-farm cell of ``docs/scene.md`` (paper section 5.2)."""
    data = resources.files("common.model").joinpath("scenes", f"{FARM_CELL}.json").read_bytes()
    return Scene.from_json(data)


def scene_targets(scene: Scene) -> dict[str, NDArray[np.float64]]:
    """The scene file's named target points (metres, base frame), in file order."""
    raw: Any = scene.extra.get("targets", [])
    out: dict[str, NDArray[np.float64]] = {}
    if not isinstance(raw, list):
        raise MessageError(f"scene targets must be a list, got {type(raw).__name__}")
    for i, item in enumerate(raw):
        if not isinstance(item, Mapping) or not isinstance(item.get("name"), str):
            raise MessageError(f"scene target {i} must be an object with a name, got {item!r}")
        position = np.asarray(item.get("position"), dtype=float)
        if position.shape != (3,) or not np.all(np.isfinite(position)):
            raise MessageError(
                f"scene target {item['name']!r}: position must be 3 finite numbers (metres), "
                f"got {item.get('position')!r}"
            )
        out[item["name"]] = position
    return out


def pose_to_se3(pose: Pose) -> pin.SE3:
    """``oMo`` of a pose; the quaternion ``(x, y, z, w)`` is normalized, a zero one refused."""
    x, y, z, w = (float(v) for v in pose.orientation)
    norm = float(np.sqrt(x * x + y * y + z * z + w * w))
    if not np.isfinite(norm) or norm < 1e-9:
        raise MessageError(f"pose orientation {list(pose.orientation)} is not a usable quaternion")
    quat = pin.Quaternion(w / norm, x / norm, y / norm, z / norm)
    return pin.SE3(quat.matrix(), np.asarray(pose.position, dtype=float))


def obstacle_geometry(obstacle: Obstacle) -> tuple[coal.ShapeBase, pin.SE3]:
    """The coal shape (centred on its frame, cylinders along z) and ``oMo`` of an obstacle."""
    if obstacle.shape == "box":
        if obstacle.size is None:
            raise MessageError(f"box obstacle {obstacle.name!r} needs a size")
        shape: coal.ShapeBase = coal.Box(*(float(s) for s in obstacle.size))
    elif obstacle.shape == "cylinder":
        if obstacle.radius is None or obstacle.length is None:
            raise MessageError(f"cylinder obstacle {obstacle.name!r} needs radius and length")
        shape = coal.Cylinder(float(obstacle.radius), float(obstacle.length))
    elif obstacle.shape == "sphere":
        if obstacle.radius is None:
            raise MessageError(f"sphere obstacle {obstacle.name!r} needs a radius")
        shape = coal.Sphere(float(obstacle.radius))
    else:
        raise MessageError(
            f"obstacle {obstacle.name!r} has shape {obstacle.shape!r}; expected box, cylinder "
            "or sphere"
        )
    return shape, pose_to_se3(obstacle.pose)
