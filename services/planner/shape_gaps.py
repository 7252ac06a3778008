"""The compiled distance bounds between two shapes: a point to an obstacle, and two primitives.

:func:`services.planner.bounds.margin_bounds` calls these per pair and state: the distance
from a sphere's centre to a box, cylinder or ball (:func:`_obstacle_distance`), and the
separating-axis lower bound of the distance between two such primitives (:func:`separation`).
They are apart from the bounds' loop because they hold geometry only (no model, no state,
no pair), so they can be held against coal's distances on their own (the test of
:func:`separation` does), and the loop then reads as the order in which the bounds tighten.

Kinds as in :mod:`services.planner.bounds`: 0 box (half sides), 1 cylinder along z (radius,
half length), 2 ball (radius); 3, a shape without a separating-axis bound (a mesh).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from common.model.algorithm.jit import njit

__all__ = ["_obstacle_distance", "separation"]

_Array = NDArray[np.float64]


@njit(cache=True, nogil=True)
def _obstacle_distance(kind: int, r: _Array, t: _Array, size: _Array, c: _Array) -> float:
    """Distance from point ``c`` (world) to an obstacle placed at (r, t)."""
    d0, d1, d2 = c[0] - t[0], c[1] - t[1], c[2] - t[2]
    x = r[0, 0] * d0 + r[1, 0] * d1 + r[2, 0] * d2
    y = r[0, 1] * d0 + r[1, 1] * d1 + r[2, 1] * d2
    z = r[0, 2] * d0 + r[1, 2] * d1 + r[2, 2] * d2
    if kind == 0:
        ox = max(abs(x) - size[0], 0.0)
        oy = max(abs(y) - size[1], 0.0)
        oz = max(abs(z) - size[2], 0.0)
        return math.sqrt(ox * ox + oy * oy + oz * oz)
    if kind == 1:
        radial = max(math.sqrt(x * x + y * y) - size[0], 0.0)
        axial = max(abs(z) - size[1], 0.0)
        return math.sqrt(radial * radial + axial * axial)
    return math.sqrt(x * x + y * y + z * z) - size[0]


@njit(cache=True, nogil=True)
def _support(kind: int, r: _Array, size: _Array, lx: float, ly: float, lz: float) -> float:
    """Half the width of a centred shape (box, cylinder along z, ball) along the unit axis L,
    its world rotation ``r``; infinite for a shape without one (then no axis bounds it)."""
    if kind == 0:
        return (
            size[0] * abs(r[0, 0] * lx + r[1, 0] * ly + r[2, 0] * lz)
            + size[1] * abs(r[0, 1] * lx + r[1, 1] * ly + r[2, 1] * lz)
            + size[2] * abs(r[0, 2] * lx + r[1, 2] * ly + r[2, 2] * lz)
        )
    if kind == 1:
        c = r[0, 2] * lx + r[1, 2] * ly + r[2, 2] * lz
        return size[0] * math.sqrt(max(0.0, 1.0 - c * c)) + size[1] * abs(c)
    if kind == 2:
        return size[0]
    return np.inf


@njit(cache=True, nogil=True)
def _axis_gap(
    ka: int, ra: _Array, pa: _Array, sa: _Array,
    kb: int, rb: _Array, pb: _Array, sb: _Array,
    lx: float, ly: float, lz: float,
) -> float:  # fmt: skip
    """A lower bound of the distance of two centred convex shapes: their gap along axis L
    (any L, normalized here; a zero L bounds nothing)."""
    norm = math.sqrt(lx * lx + ly * ly + lz * lz)
    if norm < 1e-9:
        return -np.inf
    lx, ly, lz = lx / norm, ly / norm, lz / norm
    along = abs((pb[0] - pa[0]) * lx + (pb[1] - pa[1]) * ly + (pb[2] - pa[2]) * lz)
    return along - _support(ka, ra, sa, lx, ly, lz) - _support(kb, rb, sb, lx, ly, lz)


@njit(cache=True, nogil=True)
def _closest_point(kind: int, r: _Array, t: _Array, size: _Array, c: _Array, out: _Array) -> None:
    """The point of a box or cylinder (world placement r, t) nearest to ``c`` (its centre for
    other kinds), into ``out``."""
    d0, d1, d2 = c[0] - t[0], c[1] - t[1], c[2] - t[2]
    x = r[0, 0] * d0 + r[1, 0] * d1 + r[2, 0] * d2
    y = r[0, 1] * d0 + r[1, 1] * d1 + r[2, 1] * d2
    z = r[0, 2] * d0 + r[1, 2] * d1 + r[2, 2] * d2
    if kind == 0:
        x = min(max(x, -size[0]), size[0])
        y = min(max(y, -size[1]), size[1])
        z = min(max(z, -size[2]), size[2])
    elif kind == 1:
        radial = math.sqrt(x * x + y * y)
        if radial > size[0]:
            x, y = x * size[0] / radial, y * size[0] / radial
        z = min(max(z, -size[1]), size[1])
    else:
        x, y, z = 0.0, 0.0, 0.0
    for i in range(3):
        out[i] = t[i] + r[i, 0] * x + r[i, 1] * y + r[i, 2] * z


@njit(cache=True, nogil=True)
def separation(
    ka: int, ra: _Array, pa: _Array, sa: _Array,
    kb: int, rb: _Array, pb: _Array, sb: _Array,
    scratch: _Array,
) -> float:  # fmt: skip
    """A lower bound of the distance between two boxes, cylinders or balls (world rotation
    r, centre p, size s each): the widest gap over the separating-axis candidates.

    Every unit axis L bounds the distance of two convex shapes from below by the gap of
    their projections on L. The candidates are where the nearest features usually face
    each other: each shape's face normals and axis, their cross products (edge against
    edge), the line between the centres, and the line from each centre to the nearest point
    of the other shape (corner or rim against face). Exact when those features are the
    nearest (most near contacts), a lower bound always.
    """
    best = -np.inf
    na = 3 if ka == 0 else (1 if ka == 1 else 0)
    nb = 3 if kb == 0 else (1 if kb == 1 else 0)
    first_a = 0 if ka == 0 else 2
    first_b = 0 if kb == 0 else 2
    for i in range(first_a, first_a + na):
        best = max(best, _axis_gap(ka, ra, pa, sa, kb, rb, pb, sb, ra[0, i], ra[1, i], ra[2, i]))
    for j in range(first_b, first_b + nb):
        best = max(best, _axis_gap(ka, ra, pa, sa, kb, rb, pb, sb, rb[0, j], rb[1, j], rb[2, j]))
    for i in range(first_a, first_a + na):
        for j in range(first_b, first_b + nb):
            lx = ra[1, i] * rb[2, j] - ra[2, i] * rb[1, j]
            ly = ra[2, i] * rb[0, j] - ra[0, i] * rb[2, j]
            lz = ra[0, i] * rb[1, j] - ra[1, i] * rb[0, j]
            best = max(best, _axis_gap(ka, ra, pa, sa, kb, rb, pb, sb, lx, ly, lz))
    best = max(best, _axis_gap(
        ka, ra, pa, sa, kb, rb, pb, sb, pb[0] - pa[0], pb[1] - pa[1], pb[2] - pa[2]
    ))  # fmt: skip
    _closest_point(kb, rb, pb, sb, pa, scratch)
    best = max(best, _axis_gap(
        ka, ra, pa, sa, kb, rb, pb, sb, pa[0] - scratch[0], pa[1] - scratch[1], pa[2] - scratch[2]
    ))  # fmt: skip
    _closest_point(ka, ra, pa, sa, pb, scratch)
    best = max(best, _axis_gap(
        ka, ra, pa, sa, kb, rb, pb, sb, pb[0] - scratch[0], pb[1] - scratch[1], pb[2] - scratch[2]
    ))  # fmt: skip
    return best
