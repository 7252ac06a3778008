"""Bounding spheres of coal shapes: the cheap lower bounds of the collision checker."""

from __future__ import annotations

import math

import coal
import numpy as np
from numpy.typing import NDArray

__all__ = ["bounding_spheres"]

_Array = NDArray[np.float64]


def bounding_spheres(
    shape: coal.CollisionGeometry, split: bool = True
) -> list[tuple[_Array, float]]:
    """Bounding spheres (centre in the shape frame, radius) covering a shape.

    With ``split`` a long box or cylinder gets several, one per near-cubic piece.
    """
    if isinstance(shape, coal.Sphere):
        return [(np.zeros(3), float(shape.radius))]
    if isinstance(shape, coal.Box):
        half = np.array(shape.halfSide, dtype=float)
        axis = int(np.argmax(half))
    elif isinstance(shape, coal.Cylinder):
        # A cylinder's cross-section is round: cut it along z only, into discs.
        half = np.array([shape.radius, shape.radius, shape.halfLength], dtype=float)
        axis = 2
    else:  # meshes and other shapes: one sphere around the local AABB
        shape.computeLocalAABB()
        low, high = np.array(shape.aabb_local.min_), np.array(shape.aabb_local.max_)
        return [((low + high) / 2, float(np.linalg.norm(high - low) / 2))]
    # Cut a long shape along its axis into near-cubic pieces, one sphere around each.
    widest_other = float(np.delete(half, axis).max())
    pieces = max(1, math.ceil(half[axis] / max(widest_other, 1e-3))) if split else 1
    piece = half.copy()
    piece[axis] = half[axis] / pieces
    if isinstance(shape, coal.Cylinder):
        radius = math.hypot(float(shape.radius), float(piece[2]))
    else:
        radius = float(np.linalg.norm(piece))
    out = []
    for k in range(pieces):
        centre = np.zeros(3)
        centre[axis] = -half[axis] + (2 * k + 1) * piece[axis]
        out.append((centre, radius))
    return out
