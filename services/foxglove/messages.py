"""Foxglove's ``FrameTransforms`` and ``SceneUpdate`` (JSON) of the arm, from moirs samples.

The JSON Schemas are foxglove-sdk's own (``schemas/*.json``, copied unchanged from
github.com/foxglove/foxglove-sdk ``schemas/jsonschema``, MIT licence in ``schemas/LICENSE``):
the Python wheel ships only protobuf descriptors. One :class:`FoxgloveTranslator` per robot
turns the samples that matter into Foxglove messages:

| moirs key | topic ``moirs/{robot}/foxglove/...`` | schema ``foxglove.*`` |
|---|---|---|
| ``model/urdf`` | ``transforms`` (fixed joints) | ``FrameTransforms`` |
| ``model/urdf`` | ``arm`` (every link's primitives) | ``SceneUpdate`` |
| ``scene`` | ``obstacles`` | ``SceneUpdate`` |
| ``bus/joint_states`` | ``transforms`` (moving joints) | ``FrameTransforms`` |

Each link is a frame named as in the URDF (``base_link`` is the root). A new URDF or scene
first deletes what the previous one drew (``deletions``), so an unplugged module vanishes.
"""

from __future__ import annotations

import functools
import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pinocchio as pin

from common.fabric import keys
from common.fabric.messages import JointState, Obstacle, Scene
from services.ros2_bridge.frames import (
    LinkTree,
    Part,
    Transform,
    joint_transforms,
    link_tree,
    quaternion_xyzw,
    static_transforms,
)

__all__ = [
    "FRAME_TRANSFORMS",
    "SCENE_UPDATE",
    "FoxgloveMessage",
    "FoxgloveTranslator",
    "arm_scene",
    "frame_transforms",
    "obstacle_scene",
    "schema_bytes",
    "schema_of",
    "topic",
]

FRAME_TRANSFORMS = "foxglove.FrameTransforms"
SCENE_UPDATE = "foxglove.SceneUpdate"
SCHEMAS_DIR = Path(__file__).with_name("schemas")
_FILES = {FRAME_TRANSFORMS: "FrameTransforms.json", SCENE_UPDATE: "SceneUpdate.json"}
_NS = 1_000_000_000
_FOREVER = {"sec": 0, "nsec": 0}  # a zero lifetime: until deleted
_DELETE_ALL = 1  # SceneEntityDeletion.type ALL
OBSTACLE_RGBA = (0.55, 0.42, 0.3, 0.8)


@functools.cache
def schema_bytes(name: str) -> bytes:
    """The JSON Schema of ``name`` (e.g. ``foxglove.FrameTransforms``), as shipped."""
    return (SCHEMAS_DIR / _FILES[name]).read_bytes()


def schema_of(name: str) -> dict[str, Any]:
    return dict(json.loads(schema_bytes(name)))


def topic(robot: str, what: str) -> str:
    """``moirs/{robot}/foxglove/{what}``: a Zenoh-valid name, so replay can skip it by key."""
    return f"{keys.prefix(robot)}/foxglove/{keys.validate_chunk(what, 'foxglove topic')}"


@dataclass(frozen=True)
class FoxgloveMessage:
    topic: str
    schema: str
    message: dict[str, Any]

    def to_json(self) -> bytes:
        return json.dumps(self.message, separators=(",", ":")).encode()


def _time(stamp_ns: int) -> dict[str, int]:
    sec, nsec = divmod(int(stamp_ns), _NS)
    return {"sec": sec, "nsec": nsec}


def _xyz(v: Sequence[float] | np.ndarray) -> dict[str, float]:
    return {"x": float(v[0]), "y": float(v[1]), "z": float(v[2])}


def _quaternion(q: Sequence[float]) -> dict[str, float]:
    return {"x": float(q[0]), "y": float(q[1]), "z": float(q[2]), "w": float(q[3])}


def frame_transforms(transforms: Sequence[Transform], stamp_ns: int) -> dict[str, Any]:
    stamp = _time(stamp_ns)
    return {
        "transforms": [
            {
                "timestamp": stamp,
                "parent_frame_id": t.parent,
                "child_frame_id": t.child,
                "translation": _xyz(t.translation),
                "rotation": _quaternion(t.rotation),
            }
            for t in transforms
        ]
    }


def _pose(matrix: np.ndarray) -> dict[str, Any]:
    return {
        "position": _xyz(matrix[:3, 3]),
        "orientation": _quaternion(quaternion_xyzw(matrix[:3, :3])),
    }


def _color(rgba: Sequence[float]) -> dict[str, float]:
    return {"r": float(rgba[0]), "g": float(rgba[1]), "b": float(rgba[2]), "a": float(rgba[3])}


def _primitive(
    kind: str, pose: np.ndarray, size: Sequence[float], rgba: Sequence[float]
) -> dict[str, Any]:
    out: dict[str, Any] = {"pose": _pose(pose), "size": _xyz(size), "color": _color(rgba)}
    if kind == "cylinder":  # Foxglove's cylinder may be a cone: equal scales make it straight
        out.update(bottom_scale=1.0, top_scale=1.0)
    return out


def _entity(
    stamp_ns: int, frame: str, ident: str, primitives: Sequence[tuple[str, dict[str, Any]]]
) -> dict[str, Any]:
    groups: dict[str, list[dict[str, Any]]] = {"cubes": [], "spheres": [], "cylinders": []}
    for kind, primitive in primitives:
        groups[{"box": "cubes", "sphere": "spheres", "cylinder": "cylinders"}[kind]].append(
            primitive
        )
    return {
        "timestamp": _time(stamp_ns),
        "frame_id": frame,
        "id": ident,
        "lifetime": _FOREVER,
        "frame_locked": True,  # moves with its frame as the transforms change
        "metadata": [],
        "arrows": [],
        **groups,
        "lines": [],
        "triangles": [],
        "texts": [],
        "models": [],
    }


def _scene_update(stamp_ns: int, entities: list[dict[str, Any]]) -> dict[str, Any]:
    return {
        "deletions": [{"timestamp": _time(stamp_ns), "type": _DELETE_ALL, "id": ""}],
        "entities": entities,
    }


def arm_scene(tree: LinkTree, stamp_ns: int) -> dict[str, Any]:
    """One entity per link (id ``link/<name>``) with its visual primitives, in its frame."""
    by_link: dict[str, list[Part]] = {}
    for part in tree.parts:
        by_link.setdefault(part.link, []).append(part)
    entities = [
        _entity(
            stamp_ns,
            link,
            f"link/{link}",
            [(p.kind, _primitive(p.kind, p.pose, p.size, p.rgba)) for p in parts],
        )
        for link, parts in by_link.items()
    ]
    return _scene_update(stamp_ns, entities)


def _obstacle(obstacle: Obstacle) -> tuple[str, dict[str, Any]]:
    pose = np.eye(4)
    pose[:3, 3] = obstacle.pose.position
    x, y, z, w = obstacle.pose.orientation
    pose[:3, :3] = pin.Quaternion(w, x, y, z).normalized().matrix()
    if obstacle.shape == "box":
        assert obstacle.size is not None
        return "box", _primitive("box", pose, obstacle.size, OBSTACLE_RGBA)
    assert obstacle.radius is not None
    d = 2.0 * obstacle.radius
    if obstacle.shape == "sphere":
        return "sphere", _primitive("sphere", pose, (d, d, d), OBSTACLE_RGBA)
    assert obstacle.length is not None
    return "cylinder", _primitive("cylinder", pose, (d, d, obstacle.length), OBSTACLE_RGBA)


def obstacle_scene(scene: Scene, frame: str, stamp_ns: int) -> dict[str, Any]:
    """One entity per obstacle (id ``obstacle/<name>``) in ``scene.frame`` or ``frame``."""
    entities = [
        _entity(stamp_ns, scene.frame or frame, f"obstacle/{o.name}", [_obstacle(o)])
        for o in scene.obstacles
    ]
    return _scene_update(stamp_ns, entities)


class FoxgloveTranslator:
    """The Foxglove messages of one robot's samples; keeps the latest URDF and scene.

    ``with_static``: also put the fixed joints in every joint state's ``FrameTransforms``
    (the live server does, so that a client that joins late sees the whole tree at once).
    """

    def __init__(self, robot: str, *, with_static: bool = False) -> None:
        self.robot = keys.validate_robot(robot)
        self.with_static = with_static
        self.tree: LinkTree | None = None
        self.scene: Scene | None = None
        self._static: list[Transform] = []
        self._keys = {
            keys.model_urdf(robot): self._urdf,
            keys.scene(robot): self._scene,
            keys.bus_joint_states(robot): self._joint_states,
        }
        self.transforms_topic = topic(robot, "transforms")
        self.arm_topic = topic(robot, "arm")
        self.obstacles_topic = topic(robot, "obstacles")

    def wants(self, key: str) -> bool:
        return key in self._keys

    def translate(self, key: str, payload: bytes, stamp_ns: int) -> list[FoxgloveMessage]:
        """Foxglove messages for a sample on ``key``; raises on a payload that does not decode."""
        handler = self._keys.get(key)
        return [] if handler is None else handler(payload, stamp_ns)

    def _urdf(self, payload: bytes, stamp_ns: int) -> list[FoxgloveMessage]:
        self.tree = tree = link_tree(payload.decode())
        self._static = static_transforms(tree)
        out = [
            FoxgloveMessage(
                self.transforms_topic, FRAME_TRANSFORMS, frame_transforms(self._static, stamp_ns)
            ),
            FoxgloveMessage(self.arm_topic, SCENE_UPDATE, arm_scene(tree, stamp_ns)),
        ]
        if self.scene is not None:  # obstacles in the (new) root frame
            out.append(self._obstacles(stamp_ns))
        return out

    def _obstacles(self, stamp_ns: int) -> FoxgloveMessage:
        assert self.scene is not None
        root = self.tree.root if self.tree is not None else "base_link"
        return FoxgloveMessage(
            self.obstacles_topic, SCENE_UPDATE, obstacle_scene(self.scene, root, stamp_ns)
        )

    def _scene(self, payload: bytes, stamp_ns: int) -> list[FoxgloveMessage]:
        self.scene = Scene.from_json(payload)
        return [self._obstacles(stamp_ns)]

    def _joint_states(self, payload: bytes, stamp_ns: int) -> list[FoxgloveMessage]:
        tree = self.tree
        if tree is None:
            return []
        state = JointState.from_json(payload)
        moving = joint_transforms(tree, dict(zip(state.name, state.position, strict=True)))
        transforms = [*self._static, *moving] if self.with_static else moving
        return [
            FoxgloveMessage(
                self.transforms_topic,
                FRAME_TRANSFORMS,
                frame_transforms(transforms, state.stamp_ns),
            )
        ]

    def latest(self, stamp_ns: int) -> list[FoxgloveMessage]:
        """The scene messages of the current model, again (for a client that joined late)."""
        out = []
        if self.tree is not None:
            out.append(
                FoxgloveMessage(self.arm_topic, SCENE_UPDATE, arm_scene(self.tree, stamp_ns))
            )
        if self.scene is not None:
            out.append(self._obstacles(stamp_ns))
        return out
