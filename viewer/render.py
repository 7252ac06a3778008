"""Offscreen pictures of an arm: ``render_urdf`` and ``render_sequence`` give an RGB image.

The arm's primitives come from the URDF through yourdfpy's trimesh scene (so the picture
shows exactly what the URDF says, colours included), placed at ``q``, and drawn by
:mod:`viewer.raster` over a checkered floor (10 cm tiles) with a drop shadow.
"""

from __future__ import annotations

import io
import math
from collections.abc import Sequence as Seq

import numpy as np
import yourdfpy
from numpy.typing import ArrayLike, NDArray

from common.fabric.exceptions import MoirsError
from common.model.catalogue import Catalogue
from common.model.sequence import Sequence, format_sequence
from common.model.urdf import sequence_to_urdf
from viewer.annotate import Parts, annotate, mount_parts, triad_labels, triad_parts
from viewer.raster import frame_camera, rasterise, shadow_mask, to_uint8

__all__ = [
    "DEFAULT_AZIMUTH_DEG",
    "DEFAULT_ELEVATION_DEG",
    "ViewerError",
    "arm_triangles",
    "floor_tiles",
    "load_urdf",
    "render_sequence",
    "render_urdf",
]

DEFAULT_AZIMUTH_DEG = -60.0
DEFAULT_ELEVATION_DEG = 22.0
_GROUND_ID = -1
_TILE_M = 0.1
_SUPERSAMPLE = 2
_MAX_SIDE_PX = 4096


class ViewerError(MoirsError, ValueError):
    """What the viewer cannot use: an unreadable URDF, a bad image size or joint vector."""


def load_urdf(urdf_text: str) -> yourdfpy.URDF:
    """A yourdfpy URDF with its visual scene built from the primitives (no mesh files)."""
    try:
        return yourdfpy.URDF.load(
            io.StringIO(urdf_text),
            build_scene_graph=True,
            load_meshes=True,
            build_collision_scene_graph=False,
            load_collision_meshes=False,
        )
    except Exception as exc:  # yourdfpy raises lxml, KeyError, ValueError... on bad XML
        raise ViewerError(f"the URDF cannot be read: {type(exc).__name__}: {exc}") from None


def _check_q(urdf: yourdfpy.URDF, q: ArrayLike | None) -> NDArray[np.float64]:
    n = len(urdf.actuated_joint_names)
    if q is None:
        return np.zeros(n)
    q_rad = np.asarray(q, dtype=float).reshape(-1)
    if q_rad.shape != (n,):
        raise ViewerError(
            f"expected {n} joint angles (rad) for {urdf.robot.name}, got {q_rad.size}"
        )
    if not np.isfinite(q_rad).all():
        raise ViewerError(f"joint angles must be finite, got {q_rad.tolist()}")
    return q_rad


def arm_triangles(
    urdf: yourdfpy.URDF, q: ArrayLike | None = None
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.int64]]:
    """World triangles (m, 3, 3) in metres, colours (m, 3) in [0, 1] and part ids (m,) at ``q``."""
    urdf.update_cfg(_check_q(urdf, q))
    scene = urdf.scene
    tris, colours, parts = [], [], []
    for part_id, node in enumerate(scene.graph.nodes_geometry):
        transform, geometry_name = scene.graph.get(node)
        mesh = scene.geometry[geometry_name]
        vertices = mesh.vertices @ transform[:3, :3].T + transform[:3, 3]
        tris.append(vertices[mesh.faces])
        face_rgb = np.asarray(mesh.visual.face_colors, dtype=float)[:, :3] / 255.0
        colours.append(face_rgb)
        parts.append(np.full(len(mesh.faces), part_id, dtype=np.int64))
    if not tris:
        return np.zeros((0, 3, 3)), np.zeros((0, 3)), np.zeros(0, dtype=np.int64)
    return np.concatenate(tris), np.concatenate(colours), np.concatenate(parts)


def _floor_square(points_m: NDArray[np.float64]) -> tuple[NDArray[np.float64], float]:
    """Centre (x, y) and half side in metres of the floor square under ``points_m``."""
    lo, hi = points_m[:, :2].min(axis=0), points_m[:, :2].max(axis=0)
    return (lo + hi) / 2.0, max(float((hi - lo).max()) * 0.75, 0.25)


def floor_tiles(
    points_m: NDArray[np.float64], z_m: float
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """A checkered square of tiles at height ``z_m`` under the arm: triangles and colours."""
    centre, half = _floor_square(points_m)
    first = np.floor((centre - half) / _TILE_M).astype(int)
    last = np.ceil((centre + half) / _TILE_M).astype(int)
    tris, colours = [], []
    for ix in range(first[0], last[0]):
        for iy in range(first[1], last[1]):
            x0, y0, x1, y1 = ix * _TILE_M, iy * _TILE_M, (ix + 1) * _TILE_M, (iy + 1) * _TILE_M
            a, b, c, d = (x0, y0, z_m), (x1, y0, z_m), (x1, y1, z_m), (x0, y1, z_m)
            tone = 0.93 if (ix + iy) % 2 == 0 else 0.86
            tris += [(a, b, c), (a, c, d)]
            colours += [(tone, tone, tone + 0.01)] * 2
    return np.asarray(tris, dtype=float), np.asarray(colours, dtype=float)


def _outline(image: NDArray[np.float64], part: NDArray[np.int64]) -> None:
    """Darken pixels where an arm part (id >= 0) meets another part, the floor or the sky."""
    edge = np.zeros(part.shape, dtype=bool)
    across = (part[:, 1:] != part[:, :-1]) & (np.maximum(part[:, 1:], part[:, :-1]) >= 0)
    edge[:, 1:] |= across
    edge[:, :-1] |= across
    down = (part[1:, :] != part[:-1, :]) & (np.maximum(part[1:, :], part[:-1, :]) >= 0)
    edge[1:, :] |= down
    edge[:-1, :] |= down
    image[edge] *= 0.35


def render_urdf(
    urdf_text: str,
    q: ArrayLike | None = None,
    width: int = 800,
    height: int = 600,
    azimuth_deg: float = DEFAULT_AZIMUTH_DEG,
    elevation_deg: float = DEFAULT_ELEVATION_DEG,
    title: str = "",
) -> NDArray[np.uint8]:
    """An RGB image (height, width, 3) of the URDF's robot at ``q`` (rad; zeros by default).

    The base stands on a mounting plate (and a pedestal when the arm reaches below it); an
    axis triad of the base frame with its length in cm stands on the floor; ``title`` (e.g.
    the sequence) is written in the top left corner.
    """
    for label, side in (("width", width), ("height", height)):
        if isinstance(side, bool) or not isinstance(side, int) or not 16 <= side <= _MAX_SIDE_PX:
            raise ViewerError(
                f"image {label} must be an integer in 16..{_MAX_SIDE_PX} px, got {side!r}"
            )
    urdf = load_urdf(urdf_text)
    arm, arm_rgb, arm_part = arm_triangles(urdf, q)
    if len(arm) == 0:
        raise ViewerError(f"{urdf.robot.name} has no visual geometry to render")
    points = arm.reshape(-1, 3)
    # The floor is the base's mounting plane, z = 0, unless the arm reaches below it (a pose
    # that would hit the table): then it goes down to the lowest point, so nothing is hidden,
    # and the base stands on a pedestal from that floor.
    floor_z = min(0.0, float(points[:, 2].min()) - 0.01)
    triad_at = _triad_origin(points, floor_z, azimuth_deg)
    extras = Parts.join([mount_parts(floor_z), triad_parts(triad_at)])
    n_arm = len(arm)
    arm = np.concatenate([arm, extras.triangles])
    arm_rgb = np.concatenate([arm_rgb, extras.rgb])
    arm_part = np.concatenate([arm_part, np.full(len(extras.triangles), arm_part.max() + 1)])
    points = arm.reshape(-1, 3)
    floor, floor_rgb = floor_tiles(points, floor_z)
    w, h = width * _SUPERSAMPLE, height * _SUPERSAMPLE
    labels = triad_labels(triad_at)
    framed = np.vstack([points, [label.position_m for label in labels]])
    camera = frame_camera(framed, azimuth_deg, elevation_deg, aspect=w / h)

    top, bottom = np.array([0.98, 0.98, 0.99]), np.array([0.84, 0.87, 0.91])
    ramp = np.linspace(0.0, 1.0, h)[:, None, None]
    background = np.broadcast_to(top + (bottom - top) * ramp, (h, w, 3))

    triangles = np.concatenate([arm, floor])
    rgb = np.concatenate([arm_rgb, floor_rgb])
    part = np.concatenate([arm_part, np.full(len(floor), _GROUND_ID, dtype=np.int64)])
    cull = np.concatenate([np.ones(len(arm), bool), np.zeros(len(floor), bool)])
    frame = rasterise(triangles, rgb, part, camera, w, h, background, cull=cull)

    # Drop shadow: the arm flattened straight down onto the floor, darkening floor pixels only.
    flat = arm[:n_arm].copy()
    flat[..., 2] = floor_z
    shadow = shadow_mask(flat, camera, w, h) & (frame.part == _GROUND_ID)
    frame.rgb[shadow] *= 0.72
    _outline(frame.rgb, frame.part)
    image = to_uint8(frame.rgb, _SUPERSAMPLE)
    return annotate(image, camera, labels, title=title)


def _triad_origin(
    points_m: NDArray[np.float64], floor_z_m: float, azimuth_deg: float
) -> NDArray[np.float64]:
    """Where the axis triad stands: on the floor, between the arm and the camera, to one side."""
    centre, half = _floor_square(points_m)
    az = math.radians(azimuth_deg + 35.0)
    offset = 0.75 * half * np.array([math.cos(az), math.sin(az)])
    return np.array([centre[0] + offset[0], centre[1] + offset[1], floor_z_m])


def render_sequence(
    sequence: Sequence,
    q: Seq[float] | None = None,
    width: int = 800,
    height: int = 600,
    azimuth_deg: float = DEFAULT_AZIMUTH_DEG,
    elevation_deg: float = DEFAULT_ELEVATION_DEG,
    catalogue: Catalogue | None = None,
) -> NDArray[np.uint8]:
    """An RGB image of a parsed sequence, built with :func:`common.model.urdf.sequence_to_urdf`."""
    return render_urdf(
        sequence_to_urdf(sequence, catalogue=catalogue),
        q,
        width,
        height,
        azimuth_deg,
        elevation_deg,
        title=format_sequence(sequence),
    )
