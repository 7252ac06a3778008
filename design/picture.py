"""A picture of a designed arm in its cell: the arm at its targets, the obstacles, the targets.

Built from :mod:`viewer.render`'s pieces (the arm's URDF triangles at ``q``) and
:mod:`viewer.raster` (camera, rasteriser, PNG); obstacles are :func:`viewer.scene.obstacle_mesh`
meshes. The arm is drawn at every target's solution, the first solid and the others as its
lighter ghosts, so one picture shows the whole tour.
"""

from __future__ import annotations

from collections.abc import Mapping
from collections.abc import Sequence as Seq
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from common.fabric.messages import Scene
from common.model.scene import pose_to_se3
from common.model.sequence import Sequence, format_sequence
from common.model.urdf import sequence_to_urdf

if TYPE_CHECKING:
    from viewer.annotate import Parts

__all__ = ["render_design"]

_OBSTACLE_RGB = (0.80, 0.74, 0.64)
_TARGET_RGB = (0.15, 0.65, 0.30)
_TARGET_RADIUS_M = 0.012


def _mesh_triangles(mesh: object, placement: NDArray[np.float64]) -> NDArray[np.float64]:
    vertices = np.asarray(mesh.vertices) @ placement[:3, :3].T + placement[:3, 3]  # type: ignore[attr-defined]
    return vertices[np.asarray(mesh.faces)]  # type: ignore[attr-defined]


_POSE_RGB = (
    (0.90, 0.45, 0.10),
    (0.20, 0.45, 0.85),
    (0.55, 0.25, 0.70),
    (0.10, 0.60, 0.55),
    (0.80, 0.20, 0.45),
    (0.45, 0.55, 0.10),
)


def _named(targets_m: Mapping[str, Seq[float]] | Seq[Seq[float]]) -> dict[str, Seq[float]]:
    if isinstance(targets_m, Mapping):
        return dict(targets_m)
    return {f"target {i + 1}": p for i, p in enumerate(targets_m)}


def render_design(
    sequence: Sequence,
    scene: Scene,
    poses: Seq[Seq[float]],
    targets_m: Mapping[str, Seq[float]] | Seq[Seq[float]] = (),
    width: int = 960,
    height: int = 640,
    azimuth_deg: float = -165.0,
    elevation_deg: float = 20.0,
    pose_targets: Seq[str] = (),
) -> NDArray[np.uint8]:
    """An RGB image (height, width, 3) of the arm at ``poses`` (rad) in the scene.

    ``targets_m`` are the scene's targets (by name, or a list), each drawn as a labelled
    marker on top of everything; ``pose_targets[k]`` names the target that pose k reaches:
    pose k is tinted in its own colour, which its target's marker and the legend share. The
    base stands on a mount on the floor (lowered to the cell's lowest point), with an axis
    triad of the base frame and its scale.
    """
    import trimesh

    from viewer.annotate import Label, annotate, mount_parts, rgb255, triad_labels, triad_parts
    from viewer.raster import frame_camera, rasterise, to_uint8
    from viewer.render import arm_triangles, load_urdf
    from viewer.scene import obstacle_mesh

    urdf = load_urdf(sequence_to_urdf(sequence))
    targets = _named(targets_m)
    tris, rgb, part = [], [], []
    for k, q in enumerate(poses or [[0.0] * sequence.dof]):
        arm, arm_rgb, arm_part = arm_triangles(urdf, np.asarray(q, dtype=float))
        tris.append(arm)
        tint = np.asarray(_POSE_RGB[k % len(_POSE_RGB)])
        rgb.append(arm_rgb if k == 0 else 0.35 * arm_rgb + 0.30 * tint + 0.35)  # ghosts: pale
        part.append(arm_part + 1000 * k)
    next_id = 1000 * (len(poses) + 1)
    for i, obstacle in enumerate(scene.obstacles):
        t = _mesh_triangles(obstacle_mesh(obstacle), pose_to_se3(obstacle.pose).homogeneous)
        tris.append(t)
        rgb.append(np.tile(_OBSTACLE_RGB, (len(t), 1)))
        part.append(np.full(len(t), next_id + i))
    ball = trimesh.creation.icosphere(subdivisions=2, radius=_TARGET_RADIUS_M)
    for i, p in enumerate(targets.values()):
        placement = np.eye(4)
        placement[:3, 3] = p
        t = _mesh_triangles(ball, placement)
        tris.append(t)
        rgb.append(np.tile(_TARGET_RGB, (len(t), 1)))
        part.append(np.full(len(t), 2 * next_id + i))
    lowest = float(np.concatenate(tris).reshape(-1, 3)[:, 2].min())
    floor_z = min(0.0, lowest) - 0.002  # just under the mount plate and the cell
    points = np.concatenate(tris).reshape(-1, 3)
    span = np.ptp(points[:, :2], axis=0).max()
    triad_at = np.array([*(points[:, :2].min(axis=0) + 0.08 * span), floor_z])
    extras = [mount_parts(floor_z), triad_parts(triad_at)]
    for j, extra in enumerate(extras):
        tris.append(extra.triangles)
        rgb.append(extra.rgb)
        part.append(np.full(len(extra.triangles), 3 * next_id + j))
    floor = _floor(points, floor_z)
    triangles = np.concatenate([*tris, floor.triangles])
    rgb.append(floor.rgb)
    part.append(np.full(len(floor.triangles), -1))

    colour_of = {name: _TARGET_RGB for name in targets}
    legend = []
    for k, name in enumerate(pose_targets):
        colour = _POSE_RGB[k % len(_POSE_RGB)] if k else (0.2, 0.2, 0.2)
        colour_of[name] = colour
        what = "solid" if k == 0 else "pale"
        legend.append((rgb255(colour), f"pose {k + 1} ({what}) reaches {name}"))
    legend += [
        (rgb255(_TARGET_RGB), f"{name}: not reached")
        for name in targets
        if name not in pose_targets
    ]
    labels = [
        Label((float(p[0]), float(p[1]), float(p[2])), name, rgb255(colour_of[name]))
        for name, p in targets.items()
    ] + triad_labels(triad_at)

    s = 2  # supersampling
    framed = np.vstack([np.concatenate(tris).reshape(-1, 3), [lb.position_m for lb in labels]])
    camera = frame_camera(framed, azimuth_deg, elevation_deg, aspect=width / height)
    top, bottom = np.array([0.98, 0.98, 0.99]), np.array([0.84, 0.87, 0.91])
    ramp = np.linspace(0.0, 1.0, height * s)[:, None, None]
    background = np.broadcast_to(top + (bottom - top) * ramp, (height * s, width * s, 3))
    frame = rasterise(
        triangles,
        np.concatenate(rgb),
        np.concatenate(part),
        camera,
        width * s,
        height * s,
        background,
    )
    image = to_uint8(frame.rgb, s)
    return annotate(image, camera, labels, legend, title=format_sequence(sequence))


def _floor(points_m: NDArray[np.float64], z_m: float) -> Parts:
    from viewer.annotate import Parts
    from viewer.render import floor_tiles

    triangles, rgb = floor_tiles(points_m, z_m)
    return Parts(triangles, rgb)
