"""A small software rasteriser: flat-shaded triangles, a z-buffer, outlines, PNG out.

``moirs render`` must work on a machine with no display and no GPU (CI, a container, a
headless server), where OpenGL-based renderers such as pyrender need OSMesa or EGL. The arm
is a few thousand primitive triangles, so a numpy z-buffer is fast enough (well under a
second for a 1600 x 1200 supersampled image) and has no dependency beyond numpy and zlib.

Conventions: points are in the world frame, in metres, z up. Images are ``(height, width,
3)`` arrays, row 0 at the top; colours are floats in [0, 1] until :func:`to_uint8`.
"""

from __future__ import annotations

import math
import struct
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

__all__ = [
    "BACKGROUND_ID",
    "Camera",
    "Frame",
    "encode_png",
    "frame_camera",
    "project",
    "rasterise",
    "shadow_mask",
    "to_uint8",
    "write_png",
]

Array = NDArray[np.float64]
#: part id of pixels that no triangle covers
BACKGROUND_ID = -2
_NEAR_M = 1e-3


@dataclass(frozen=True)
class Camera:
    """A pinhole camera at ``eye_m`` looking at ``target_m``; ``fov_deg`` is the vertical FOV."""

    eye_m: tuple[float, float, float]
    target_m: tuple[float, float, float]
    up: tuple[float, float, float] = (0.0, 0.0, 1.0)
    fov_deg: float = 30.0

    def basis(self) -> tuple[Array, Array, Array]:
        """(right, up, forward) unit vectors of the camera, in the world frame."""
        forward = np.subtract(self.target_m, self.eye_m).astype(float)
        forward /= np.linalg.norm(forward)
        right = np.cross(forward, self.up)
        if np.linalg.norm(right) < 1e-9:  # looking straight along `up`
            right = np.cross(forward, (0.0, 1.0, 0.0))
        right /= np.linalg.norm(right)
        return right, np.cross(right, forward), forward


def frame_camera(
    points_m: Array,
    azimuth_deg: float,
    elevation_deg: float,
    aspect: float,
    fov_deg: float = 30.0,
    margin: float = 1.12,
) -> Camera:
    """A camera on a sphere around ``points_m`` (n, 3) that fits them all in view.

    Azimuth is measured about z from +x, elevation up from the xy plane.
    """
    lo, hi = points_m.min(axis=0), points_m.max(axis=0)
    centre = (lo + hi) / 2.0
    radius = max(float(np.linalg.norm(points_m - centre, axis=1).max()), 1e-3)
    half_fov = math.radians(fov_deg) / 2.0
    # The narrower of the two fields of view decides the distance.
    half_fov = min(half_fov, math.atan(math.tan(half_fov) * aspect))
    distance = margin * radius / math.sin(half_fov)
    az, el = math.radians(azimuth_deg), math.radians(elevation_deg)
    direction = np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
    camera = Camera(tuple(centre + distance * direction), tuple(centre), fov_deg=fov_deg)
    # The bounding sphere is loose for a long thin arm: recentre on the points' screen box
    # and move closer until that box fills the view (a few fixed-point steps suffice).
    height_px = 1000.0
    width_px = height_px * aspect
    for _ in range(4):
        screen, depth = _project(camera, points_m, int(width_px), int(height_px))
        (sx0, sy0), (sx1, sy1) = screen.min(axis=0), screen.max(axis=0)
        fill = max((sx1 - sx0) / width_px, (sy1 - sy0) / height_px) * margin
        right, up, _ = camera.basis()
        focal = (height_px / 2.0) / math.tan(math.radians(fov_deg) / 2.0)
        mean_depth = float(depth.mean())
        shift = ((sx0 + sx1) / 2 - width_px / 2) * right - ((sy0 + sy1) / 2 - height_px / 2) * up
        target = np.asarray(camera.target_m) + shift * mean_depth / focal
        distance *= max(fill, 0.05)
        camera = Camera(tuple(target + distance * direction), tuple(target), fov_deg=fov_deg)
    return camera


@dataclass(frozen=True)
class Frame:
    """The buffers of one rasterised image."""

    rgb: Array  # (h, w, 3)
    inverse_depth: Array  # (h, w), 1/m; 0 where nothing was drawn
    part: NDArray[np.int64]  # (h, w), the part id of the nearest triangle, or BACKGROUND_ID


def _project(camera: Camera, points_m: Array, width: int, height: int) -> tuple[Array, Array]:
    """Screen coordinates (..., 2) in pixels and depth (...) in metres along the view axis."""
    right, up, forward = camera.basis()
    rel = points_m - np.asarray(camera.eye_m)
    depth = rel @ forward
    focal = (height / 2.0) / math.tan(math.radians(camera.fov_deg) / 2.0)
    safe = np.where(depth > _NEAR_M, depth, _NEAR_M)
    sx = width / 2.0 + focal * (rel @ right) / safe
    sy = height / 2.0 - focal * (rel @ up) / safe
    return np.stack([sx, sy], axis=-1), depth


def project(camera: Camera, points_m: Array, width: int, height: int) -> tuple[Array, Array]:
    """Pixel coordinates (x (n,), y (n,)) of ``points_m`` (n, 3) and their depths (n,) in m."""
    screen, depth = _project(camera, points_m, width, height)
    return (screen[..., 0], screen[..., 1]), depth  # type: ignore[return-value]


def _covered(
    tri_px: Array, width: int, height: int
) -> tuple[NDArray[np.intp], NDArray[np.intp], Array] | None:
    """Pixels whose centres lie in a screen triangle: (rows, cols, barycentrics (k, 3))."""
    x0, x1 = (
        max(math.floor(tri_px[:, 0].min()), 0),
        min(math.ceil(tri_px[:, 0].max()), width - 1),
    )
    y0, y1 = (
        max(math.floor(tri_px[:, 1].min()), 0),
        min(math.ceil(tri_px[:, 1].max()), height - 1),
    )
    if x0 > x1 or y0 > y1:
        return None
    (ax, ay), (bx, by), (cx, cy) = tri_px
    area = (bx - ax) * (cy - ay) - (cx - ax) * (by - ay)
    if abs(area) < 1e-12:
        return None
    ys, xs = np.mgrid[y0 : y1 + 1, x0 : x1 + 1]
    px, py = xs + 0.5, ys + 0.5
    w0 = ((bx - px) * (cy - py) - (cx - px) * (by - py)) / area
    w1 = ((cx - px) * (ay - py) - (ax - px) * (cy - py)) / area
    w2 = 1.0 - w0 - w1
    inside = (w0 >= 0) & (w1 >= 0) & (w2 >= 0)
    if not inside.any():
        return None
    return ys[inside], xs[inside], np.stack([w0[inside], w1[inside], w2[inside]], axis=1)


def _shade(triangles_m: Array, camera: Camera) -> Array:
    """Lambert intensity per triangle: a key light above-left of the camera, plus a headlight."""
    right, up, forward = camera.basis()
    normals = np.cross(triangles_m[:, 1] - triangles_m[:, 0], triangles_m[:, 2] - triangles_m[:, 0])
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    key = -0.45 * right + 0.75 * up - 0.5 * forward
    key /= np.linalg.norm(key)
    # abs(): primitives are closed, so a face we see from behind is a cap seen through a cut;
    # lighting it like its front keeps thin parts readable.
    diffuse = np.clip(normals @ key, 0.0, 1.0)
    head = np.abs(normals @ forward)
    return np.clip(0.30 + 0.55 * diffuse + 0.25 * head, 0.0, 1.0)


def rasterise(
    triangles_m: Array,
    rgb: Array,
    part: NDArray[np.int64],
    camera: Camera,
    width: int,
    height: int,
    background: Array,
    cull: NDArray[np.bool_] | None = None,
) -> Frame:
    """Draw triangles (m, 3, 3) with flat colours ``rgb`` (m, 3) over ``background`` (h, w, 3).

    ``part`` (m,) labels which object each triangle belongs to (for outlines); ``cull`` (m,)
    marks closed-surface triangles whose back faces may be skipped.
    """
    image = background.astype(float).copy()
    inv_depth = np.zeros((height, width))
    part_buf = np.full((height, width), BACKGROUND_ID, dtype=np.int64)
    if len(triangles_m) == 0:
        return Frame(image, inv_depth, part_buf)
    screen, depth = _project(camera, triangles_m, width, height)
    colours = rgb * _shade(triangles_m, camera)[:, None]
    centroids = triangles_m.mean(axis=1)
    normals = np.cross(triangles_m[:, 1] - triangles_m[:, 0], triangles_m[:, 2] - triangles_m[:, 0])
    facing = np.einsum("ij,ij->i", normals, np.asarray(camera.eye_m) - centroids) > 0
    keep = (depth > _NEAR_M).all(axis=1)
    if cull is not None:
        keep &= facing | ~cull
    for i in np.flatnonzero(keep):
        hit = _covered(screen[i], width, height)
        if hit is None:
            continue
        rows, cols, bary = hit
        z = bary @ (1.0 / depth[i])  # 1/z is linear in screen space
        nearer = z > inv_depth[rows, cols]
        rows, cols = rows[nearer], cols[nearer]
        inv_depth[rows, cols] = z[nearer]
        image[rows, cols] = colours[i]
        part_buf[rows, cols] = part[i]
    return Frame(image, inv_depth, part_buf)


def shadow_mask(triangles_m: Array, camera: Camera, width: int, height: int) -> NDArray[np.bool_]:
    """Pixels covered by the triangles, with no depth test (for a drop shadow on the ground)."""
    mask = np.zeros((height, width), dtype=bool)
    screen, depth = _project(camera, triangles_m, width, height)
    for i in np.flatnonzero((depth > _NEAR_M).all(axis=1)):
        hit = _covered(screen[i], width, height)
        if hit is not None:
            mask[hit[0], hit[1]] = True
    return mask


def to_uint8(image: Array, supersample: int = 1) -> NDArray[np.uint8]:
    """Average ``supersample`` x ``supersample`` blocks (anti-aliasing) and quantise to 8 bits."""
    if supersample > 1:
        h, w, c = image.shape
        image = image.reshape(h // supersample, supersample, w // supersample, supersample, c)
        image = image.mean(axis=(1, 3))
    return np.clip(np.rint(image * 255.0), 0, 255).astype(np.uint8)


def encode_png(image: NDArray[np.uint8]) -> bytes:
    """PNG bytes of an RGB image (h, w, 3) of uint8: 8-bit truecolour, no filter."""
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"expected an (h, w, 3) uint8 image, got {image.dtype} {image.shape}")
    height, width = image.shape[:2]

    def chunk(tag: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data))

    rows = np.concatenate([np.zeros((height, 1), np.uint8), image.reshape(height, -1)], axis=1)
    header = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", header)
        + chunk(b"IDAT", zlib.compress(rows.tobytes(), 9))
        + chunk(b"IEND", b"")
    )


def write_png(path: str | Path, image: NDArray[np.uint8]) -> None:
    Path(path).write_bytes(encode_png(image))
