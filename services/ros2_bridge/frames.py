"""Link frames and parts of an arm, read from its URDF: what ``/tf`` and Foxglove show.

ROS publishes one transform per URDF joint, parent link -> child link (robot_state_publisher's
convention): fixed joints once on ``/tf_static``, moving joints on ``/tf`` with every joint
state. Foxglove's ``FrameTransforms`` uses the same tree, and its ``SceneUpdate`` draws each
link's visual primitives in the link's frame. yourdfpy parses the URDF; the transforms are
4x4 homogeneous matrices (metres), rotations as unit quaternions ``(x, y, z, w)``.
"""

from __future__ import annotations

import io
from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import pinocchio as pin
from numpy.typing import NDArray

from common.fabric.exceptions import MessageError

if TYPE_CHECKING:
    import yourdfpy

__all__ = [
    "LinkTree",
    "Part",
    "Transform",
    "UrdfJoint",
    "joint_transforms",
    "link_tree",
    "quaternion_xyzw",
    "static_transforms",
]

Matrix = NDArray[np.float64]
_MOVING = frozenset({"revolute", "continuous", "prismatic"})


@dataclass(frozen=True)
class UrdfJoint:
    """A URDF joint: ``origin`` (4x4, parent link frame), unit ``axis`` in the joint frame."""

    name: str
    type: str
    parent: str
    child: str
    origin: Matrix
    axis: Matrix

    @property
    def moving(self) -> bool:
        return self.type in _MOVING


@dataclass(frozen=True)
class Part:
    """One visual primitive of a link: ``kind`` box/cylinder/sphere; sizes in metres.

    ``size`` is (x, y, z) for a box, (2r, 2r, length) for a cylinder along z, (2r, 2r, 2r)
    for a sphere; ``pose`` is in the link's frame; ``rgba`` in 0..1.
    """

    link: str
    kind: str
    pose: Matrix
    size: tuple[float, float, float]
    rgba: tuple[float, float, float, float]


@dataclass(frozen=True)
class Transform:
    """``child`` in ``parent``'s frame: translation (m) and quaternion (x, y, z, w)."""

    parent: str
    child: str
    translation: tuple[float, float, float]
    rotation: tuple[float, float, float, float]


@dataclass(frozen=True)
class LinkTree:
    """The joint tree of a URDF, its root link and its parts."""

    robot_name: str
    root: str
    joints: tuple[UrdfJoint, ...]
    parts: tuple[Part, ...]

    @property
    def moving_joint_names(self) -> tuple[str, ...]:
        return tuple(j.name for j in self.joints if j.moving)

    @property
    def links(self) -> tuple[str, ...]:
        return (self.root, *(j.child for j in self.joints))


def _rgba(visual: yourdfpy.Visual, materials: Mapping[str, tuple[float, ...]]) -> tuple[float, ...]:
    material = visual.material
    if material is None:
        return (0.7, 0.7, 0.7, 1.0)
    if material.color is not None:
        return tuple(float(c) for c in material.color.rgba)
    return materials.get(material.name or "", (0.7, 0.7, 0.7, 1.0))


def _part(link: str, visual: yourdfpy.Visual, rgba: tuple[float, ...]) -> Part | None:
    geometry = visual.geometry
    pose = np.eye(4) if visual.origin is None else np.asarray(visual.origin, dtype=float)
    size: tuple[float, float, float]
    if geometry.box is not None:
        x, y, z = (float(v) for v in geometry.box.size)
        kind, size = "box", (x, y, z)
    elif geometry.cylinder is not None:
        d = 2.0 * float(geometry.cylinder.radius)
        kind, size = "cylinder", (d, d, float(geometry.cylinder.length))
    elif geometry.sphere is not None:
        d = 2.0 * float(geometry.sphere.radius)
        kind, size = "sphere", (d, d, d)
    else:
        return None  # a mesh: moirs URDFs have none, and Foxglove would need the file
    r, g, b, a = rgba
    return Part(link, kind, pose, size, (r, g, b, a))


def link_tree(urdf_text: str) -> LinkTree:
    """Parse a URDF; raises :class:`MessageError` naming what is wrong with it."""
    # Imported here: yourdfpy brings trimesh and scipy (0.7 s), which the recorder, the ROS 2
    # bridge and Foxglove's server need only once a URDF comes, not to start (a restarted
    # recorder records sooner; its warm spare imports it beforehand, services/recorder/cli.py)
    import yourdfpy

    try:
        urdf = yourdfpy.URDF.load(
            io.StringIO(urdf_text), build_scene_graph=False, load_meshes=False
        )
    except Exception as exc:  # yourdfpy raises lxml, KeyError, ValueError... on bad XML
        raise MessageError(f"the URDF cannot be read: {type(exc).__name__}: {exc}") from None
    robot = urdf.robot
    joints = tuple(
        UrdfJoint(
            name=j.name,
            type=j.type,
            parent=j.parent,
            child=j.child,
            origin=np.eye(4) if j.origin is None else np.asarray(j.origin, dtype=float),
            axis=np.asarray(j.axis if j.axis is not None else (1.0, 0.0, 0.0), dtype=float),
        )
        for j in robot.joints
    )
    children = {j.child for j in joints}
    roots = [link.name for link in robot.links if link.name not in children]
    if len(roots) != 1:
        raise MessageError(f"the URDF {robot.name!r} must have one root link, found {roots}")
    materials = {
        m.name: tuple(float(c) for c in m.color.rgba)
        for m in robot.materials
        if m.color is not None
    }
    parts = tuple(
        part
        for link in robot.links
        for visual in link.visuals
        if (part := _part(link.name, visual, _rgba(visual, materials))) is not None
    )
    return LinkTree(robot.name, roots[0], joints, parts)


def quaternion_xyzw(rotation: Matrix) -> tuple[float, float, float, float]:
    x, y, z, w = (float(c) for c in pin.Quaternion(rotation).coeffs())
    return (x, y, z, w)


def _transform(joint: UrdfJoint, matrix: Matrix) -> Transform:
    t = matrix[:3, 3]
    return Transform(
        joint.parent,
        joint.child,
        (float(t[0]), float(t[1]), float(t[2])),
        quaternion_xyzw(matrix[:3, :3]),
    )


def _motion(joint: UrdfJoint, value: float) -> Matrix:
    motion = np.eye(4)
    if joint.type == "prismatic":
        motion[:3, 3] = joint.axis * value
    else:
        motion[:3, :3] = pin.AngleAxis(value, joint.axis / np.linalg.norm(joint.axis)).matrix()
    return motion


def static_transforms(tree: LinkTree) -> list[Transform]:
    """One transform per joint that does not move (``/tf_static``)."""
    return [_transform(j, j.origin) for j in tree.joints if not j.moving]


def joint_transforms(tree: LinkTree, positions: Mapping[str, float]) -> list[Transform]:
    """One transform per moving joint at ``positions`` (rad or m, by joint name).

    Raises :class:`MessageError` naming the moving joints that ``positions`` lacks.
    """
    missing = [name for name in tree.moving_joint_names if name not in positions]
    if missing:
        raise MessageError(
            f"joint state names {sorted(positions)} do not cover {tree.robot_name}'s moving "
            f"joints {list(tree.moving_joint_names)}: missing {missing}"
        )
    return [
        _transform(j, j.origin @ _motion(j, float(positions[j.name])))
        for j in tree.joints
        if j.moving
    ]
