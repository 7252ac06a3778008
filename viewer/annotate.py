"""What makes a rendered arm readable: a base mount, an axis triad with a scale, labels, a legend.

The 3-D parts (mount, triad) are triangles drawn by :mod:`viewer.raster` with the arm, so they
are lit and hidden like it; the 2-D parts (target markers, labels, legend) are drawn on the
finished image with Pillow, on top, so that no target is ever hidden behind the arm.
"""

from __future__ import annotations

from collections.abc import Sequence as Seq
from dataclasses import dataclass

import numpy as np
import trimesh
from numpy.typing import ArrayLike, NDArray
from PIL import Image, ImageDraw, ImageFont

from viewer.raster import Camera, project

__all__ = [
    "AXIS_LENGTH_M",
    "Label",
    "Parts",
    "annotate",
    "mount_parts",
    "rgb255",
    "triad_labels",
    "triad_parts",
]

AXIS_LENGTH_M = 0.1
_MOUNT_RGB = (0.36, 0.38, 0.42)
_AXIS_RGB = ((0.85, 0.15, 0.12), (0.15, 0.62, 0.20), (0.15, 0.35, 0.90))
_INK = (30, 32, 36)


@dataclass(frozen=True)
class Parts:
    """Triangles (m, 3, 3) in metres with their colours (m, 3) in [0, 1]."""

    triangles: NDArray[np.float64]
    rgb: NDArray[np.float64]

    @staticmethod
    def join(parts: Seq[Parts]) -> Parts:
        if not parts:
            return Parts(np.zeros((0, 3, 3)), np.zeros((0, 3)))
        return Parts(
            np.concatenate([p.triangles for p in parts]), np.concatenate([p.rgb for p in parts])
        )


@dataclass(frozen=True)
class Label:
    """A text at a 3-D point, with a ring marker there in ``rgb`` (0-255)."""

    position_m: tuple[float, float, float]
    text: str
    rgb: tuple[int, int, int] = _INK
    marker: bool = True
    anchor: str = "la"  # Pillow's text anchor at the point: left-ascender; "rt": right-top


def _mesh(mesh: trimesh.Trimesh, rgb: Seq[float]) -> Parts:
    tris = np.asarray(mesh.vertices)[np.asarray(mesh.faces)]
    return Parts(tris, np.tile(np.asarray(rgb, dtype=float), (len(tris), 1)))


def mount_parts(floor_z_m: float, base_radius_m: float = 0.06) -> Parts:
    """A mounting plate under the base (z = 0), and a pedestal down to the floor below it."""
    plate_m = 0.012
    parts = [_cylinder(base_radius_m * 1.3, -plate_m, 0.0, _MOUNT_RGB)]
    if floor_z_m < -plate_m - 1e-3:
        # The arm reaches below its base: the base stands on a pedestal, not in the air.
        parts.append(_cylinder(base_radius_m * 0.8, floor_z_m, -plate_m, _MOUNT_RGB))
        parts.append(_cylinder(base_radius_m * 1.6, floor_z_m, floor_z_m + plate_m, _MOUNT_RGB))
    return Parts.join(parts)


def _cylinder(radius_m: float, z0_m: float, z1_m: float, rgb: Seq[float]) -> Parts:
    mesh = trimesh.creation.cylinder(radius=radius_m, height=z1_m - z0_m, sections=40)
    mesh.apply_translation((0.0, 0.0, (z0_m + z1_m) / 2.0))
    return _mesh(mesh, rgb)


def triad_parts(origin_m: ArrayLike, length_m: float = AXIS_LENGTH_M) -> Parts:
    """x (red), y (green), z (blue) arrows of ``length_m`` at ``origin_m``, in the base's axes."""
    parts = []
    radius = length_m * 0.035
    for axis, rgb in enumerate(_AXIS_RGB):
        shaft = trimesh.creation.cylinder(radius=radius, height=length_m * 0.8, sections=12)
        shaft.apply_translation((0.0, 0.0, length_m * 0.4))
        tip = trimesh.creation.cone(radius=radius * 2.6, height=length_m * 0.2, sections=12)
        tip.apply_translation((0.0, 0.0, length_m * 0.8))
        arrow: trimesh.Trimesh = trimesh.util.concatenate([shaft, tip])  # type: ignore[assignment]
        if axis == 0:
            arrow.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, (0, 1, 0)))
        elif axis == 1:
            arrow.apply_transform(trimesh.transformations.rotation_matrix(-np.pi / 2, (1, 0, 0)))
        arrow.apply_translation(np.asarray(origin_m, dtype=float))
        parts.append(_mesh(arrow, rgb))
    return Parts.join(parts)


def triad_labels(origin_m: ArrayLike, length_m: float = AXIS_LENGTH_M) -> list[Label]:
    """The axis names at the arrow tips and the scale at the origin."""
    o = np.asarray(origin_m, dtype=float)
    labels = [
        Label(_point(o + 1.12 * length_m * np.eye(3)[i]), name, rgb255(rgb), marker=False)
        for i, (name, rgb) in enumerate(zip("xyz", _AXIS_RGB, strict=True))
    ]
    centimetres = round(length_m * 100)
    labels.append(Label(_point(o), f"axes {centimetres} cm ", _INK, marker=False, anchor="rt"))
    return labels


def _point(p: ArrayLike) -> tuple[float, float, float]:
    x, y, z = (float(v) for v in np.asarray(p, dtype=float).reshape(3))
    return x, y, z


def rgb255(rgb: Seq[float]) -> tuple[int, int, int]:
    """A colour in [0, 1] as Pillow's 0-255."""
    r, g, b = (round(255 * c) for c in rgb)
    return r, g, b


def _font(size_px: int) -> ImageFont.FreeTypeFont | ImageFont.ImageFont:
    # Pillow's own font (Aileron, bundled with FreeType builds) scales; the bitmap one does not.
    try:
        return ImageFont.load_default(size=size_px)
    except (TypeError, OSError):
        return ImageFont.load_default()


def annotate(
    image: NDArray[np.uint8],
    camera: Camera,
    labels: Seq[Label] = (),
    legend: Seq[tuple[tuple[int, int, int], str]] = (),
    title: str = "",
) -> NDArray[np.uint8]:
    """``image`` with ``labels`` at their projected points, a ``legend`` box and a ``title``."""
    height, width = image.shape[:2]
    picture = Image.fromarray(image)
    draw = ImageDraw.Draw(picture)
    size = max(11, round(height / 38))
    font = _font(size)
    for label in labels:
        (sx, sy), depth = project(camera, np.asarray([label.position_m]), width, height)
        x, y = float(sx[0]), float(sy[0])
        if depth[0] <= 0:
            continue
        if label.marker:
            r = max(4, size // 2)
            draw.ellipse((x - r, y - r, x + r, y + r), outline=label.rgb, width=max(2, r // 3))
            draw.ellipse((x - 2, y - 2, x + 2, y + 2), fill=label.rgb)
            x, y = x + r + 3, y - r - size
        text_w = draw.textlength(label.text, font=font)
        if label.anchor.startswith("r"):
            x = max(x, text_w + 2)
        else:
            x = min(max(x, 2), width - text_w - 2)
        y = min(max(y, 2), height - size - 2)
        # A white halo keeps the text readable over the arm, the floor or an obstacle.
        draw.text(
            (x, y),
            label.text,
            fill=label.rgb,
            font=font,
            anchor=label.anchor,
            stroke_width=2,
            stroke_fill="white",
        )
    if title:
        draw.text((8, 6), title, fill=_INK, font=font, stroke_width=2, stroke_fill="white")
    if legend:
        line = size + 6
        box_w = 16 + size + max(int(draw.textlength(text, font=font)) for _, text in legend)
        # Top right: the title is top left, and the floor (with the triad) fills the bottom.
        x0, y0 = width - box_w - 10, 12
        box = (x0 - 6, y0 - 6, width - 6, y0 + line * len(legend))
        draw.rectangle(box, fill=(255, 255, 255), outline=_INK)
        for i, (rgb, text) in enumerate(legend):
            y = y0 + i * line
            draw.rectangle((x0, y + 2, x0 + size - 2, y + size), fill=rgb, outline=_INK)
            draw.text((x0 + size + 6, y), text, fill=_INK, font=font)
    return np.asarray(picture, dtype=np.uint8).copy()
