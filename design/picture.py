"""A picture of a designed arm in its cell: the arm at its targets, the obstacles, the targets.

Built from :mod:`viewer.render`'s pieces (the arm's URDF triangles at ``q``) and
:mod:`viewer.raster` (camera, rasteriser, PNG); obstacles are :func:`viewer.scene.obstacle_mesh`
meshes. The arm is drawn at every target's solution, the first solid and the others as its
lighter ghosts, so one picture shows the whole tour.
"""

from __future__ import annotations

from collections.abc import Sequence as Seq

import numpy as np
from numpy.typing import NDArray

from common.fabric.messages import Scene
from common.model.scene import pose_to_se3
from common.model.sequence import Sequence
from common.model.urdf import sequence_to_urdf

__all__ = ["render_design"]

_OBSTACLE_RGB = (0.80, 0.74, 0.64)
_TARGET_RGB = (0.15, 0.65, 0.30)
_TARGET_RADIUS_M = 0.012


def _mesh_triangles(mesh: object, placement: NDArray[np.float64]) -> NDArray[np.float64]:
    vertices = np.asarray(mesh.vertices) @ placement[:3, :3].T + placement[:3, 3]  # type: ignore[attr-defined]
    return vertices[np.asarray(mesh.faces)]  # type: ignore[attr-defined]


def render_design(
    sequence: Sequence,
    scene: Scene,
    poses: Seq[Seq[float]],
    targets_m: Seq[Seq[float]] = (),
    width: int = 960,
    height: int = 640,
    azimuth_deg: float = -165.0,
    elevation_deg: float = 20.0,
) -> NDArray[np.uint8]:
    """An RGB image (height, width, 3) of the arm at ``poses`` (rad) in the scene."""
    import trimesh

    from viewer.raster import frame_camera, rasterise, to_uint8
    from viewer.render import arm_triangles, load_urdf
    from viewer.scene import obstacle_mesh

    urdf = load_urdf(sequence_to_urdf(sequence))
    tris, rgb, part = [], [], []
    for k, q in enumerate(poses or [[0.0] * sequence.dof]):
        arm, arm_rgb, arm_part = arm_triangles(urdf, np.asarray(q, dtype=float))
        tris.append(arm)
        rgb.append(arm_rgb if k == 0 else 0.55 * arm_rgb + 0.45)  # ghosts: paler
        part.append(arm_part + 1000 * k)
    next_id = 1000 * (len(poses) + 1)
    for i, obstacle in enumerate(scene.obstacles):
        t = _mesh_triangles(obstacle_mesh(obstacle), pose_to_se3(obstacle.pose).homogeneous)
        tris.append(t)
        rgb.append(np.tile(_OBSTACLE_RGB, (len(t), 1)))
        part.append(np.full(len(t), next_id + i))
    ball = trimesh.creation.icosphere(subdivisions=2, radius=_TARGET_RADIUS_M)
    for i, p in enumerate(targets_m):
        placement = np.eye(4)
        placement[:3, 3] = p
        t = _mesh_triangles(ball, placement)
        tris.append(t)
        rgb.append(np.tile(_TARGET_RGB, (len(t), 1)))
        part.append(np.full(len(t), 2 * next_id + i))
    triangles = np.concatenate(tris)
    s = 2  # supersampling
    camera = frame_camera(
        triangles.reshape(-1, 3), azimuth_deg, elevation_deg, aspect=width / height
    )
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
    return to_uint8(frame.rgb, s)
