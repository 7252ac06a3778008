"""The collision checker's lower bounds, compiled (numba): FK and every pair's bound per state.

:class:`services.planner.collision.CollisionChecker` bounds every checked pair's margin
from below with bounding spheres before coal computes exact distances for the close ones.
Over numpy that cost 1-3 ms per batch of states (temporaries for every sphere, obstacle and
state), most of a plan's time; here one compiled loop per state does the joint placements,
the self-pair sphere distances and the sphere-to-box/cylinder/ball distances, with no
temporaries: tens of microseconds per batch. The arithmetic is the numpy version's, so the
bounds are the same numbers (``tests/test_planner.py`` holds them under coal's distances).

Joints are 1-DoF: kind 0 revolute about ``axis``, 1 prismatic along it (joint frame), read
from pinocchio's motion subspace. Obstacle kinds: 0 box (half sides), 1 cylinder along z
(radius, half length), 2 ball (radius).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import coal
import numpy as np
import pinocchio as pin
from numpy.typing import NDArray

from common.model.algorithm.jit import njit

__all__ = [
    "JointArrays",
    "body_spheres",
    "joint_arrays",
    "margin_bounds",
    "separation",
    "shape_arrays",
]

_Array = NDArray[np.float64]
_Ints = NDArray[np.int64]


@dataclass(frozen=True)
class JointArrays:
    """Every joint of a model with 1-DoF joints: parent, q index, placement in the parent,
    axis (joint frame) and kind (0 revolute, 1 prismatic); index 0 is the universe."""

    parents: _Ints
    idx_q: _Ints
    rotation: _Array
    translation: _Array
    axis: _Array
    kind: _Ints


def joint_arrays(model: pin.Model) -> JointArrays:
    """The joints as flat arrays, axes from pinocchio's motion subspace ``S``."""
    data = model.createData()
    q = pin.neutral(model)
    pin.forwardKinematics(model, data, q)
    pin.computeJointJacobians(model, data, q)
    n = model.njoints
    axis, kind = np.zeros((n, 3)), np.zeros(n, dtype=np.int64)
    for j in range(1, n):
        s = np.asarray(data.joints[j].S, dtype=float).reshape(6)
        kind[j] = 0 if np.linalg.norm(s[3:]) > 1e-12 else 1
        axis[j] = s[3:] if kind[j] == 0 else s[:3]
    return JointArrays(
        parents=np.array(model.parents, dtype=np.int64),
        idx_q=np.array([max(model.joints[j].idx_q, 0) for j in range(n)], dtype=np.int64),
        rotation=np.array([m.rotation for m in model.jointPlacements]),
        translation=np.array([m.translation for m in model.jointPlacements]),
        axis=axis,
        kind=kind,
    )


def shape_arrays(objects: list[pin.GeometryObject]) -> tuple[_Ints, _Array, _Array, _Array]:
    """(kind, rotation, translation, size) of each geometry in its joint's frame, for the
    separating-axis bounds: kind 0 box (half sides), 1 cylinder (radius, half length), 2
    ball (radius), 3 anything else (meshes: bounded by their spheres only)."""
    kinds, sizes = np.full(len(objects), 3, dtype=np.int64), np.zeros((len(objects), 3))
    for g, obj in enumerate(objects):
        shape = obj.geometry
        if isinstance(shape, coal.Box):
            kinds[g], sizes[g] = 0, np.array(shape.halfSide, dtype=float)
        elif isinstance(shape, coal.Cylinder):
            kinds[g], sizes[g, :2] = 1, (shape.radius, shape.halfLength)
        elif isinstance(shape, coal.Sphere):
            kinds[g], sizes[g, 0] = 2, shape.radius
    rotation = np.array([obj.placement.rotation for obj in objects]).reshape(-1, 3, 3)
    translation = np.array([obj.placement.translation for obj in objects]).reshape(-1, 3)
    return kinds, rotation, translation, sizes


def body_spheres(
    joint: _Ints, centre: _Array, radius: _Array, n_joints: int
) -> tuple[_Array, _Array]:
    """(centre, radius) of one sphere per joint around its geometries' spheres (``joint``,
    ``centre`` in the joint's frame, ``radius`` each): the first, coarsest bound to obstacles.
    A joint without geometry gets radius -1."""
    body_centre = np.zeros((n_joints, 3))
    body_radius = np.full(n_joints, -1.0)
    for j in np.unique(joint).tolist():
        on = joint == j
        body_centre[j] = (centre[on].min(axis=0) + centre[on].max(axis=0)) / 2
        body_radius[j] = (np.linalg.norm(centre[on] - body_centre[j], axis=1) + radius[on]).max()
    return body_centre, body_radius


@njit(cache=True, nogil=True)
def _placements(q: _Array, joints: tuple, rot: _Array, pos: _Array, fixed: _Array) -> None:
    """Joint placements in the world at ``q`` into ``rot``, ``pos`` (no allocation)."""
    parents, idx_q, rot0, pos0, axis, kind = joints
    for i in range(3):
        pos[0, i] = 0.0
        for k in range(3):
            rot[0, i, k] = 1.0 if i == k else 0.0
    for j in range(1, parents.size):
        p = parents[j]
        _compose(rot[p], pos[p], rot0[j], pos0[j], rot[j], pos[j])
        angle = q[idx_q[j]]
        x, y, z = axis[j, 0], axis[j, 1], axis[j, 2]
        if kind[j] == 0:
            c, s = math.cos(angle), math.sin(angle)
            v = 1.0 - c
            fixed[:, :] = rot[j]
            for i in range(3):
                f0, f1, f2 = fixed[i, 0], fixed[i, 1], fixed[i, 2]
                rot[j, i, 0] = (
                    f0 * (c + x * x * v) + f1 * (y * x * v + z * s) + f2 * (z * x * v - y * s)
                )
                rot[j, i, 1] = (
                    f0 * (x * y * v - z * s) + f1 * (c + y * y * v) + f2 * (z * y * v + x * s)
                )
                rot[j, i, 2] = (
                    f0 * (x * z * v + y * s) + f1 * (y * z * v - x * s) + f2 * (c + z * z * v)
                )
        else:
            for i in range(3):
                pos[j, i] += (rot[j, i, 0] * x + rot[j, i, 1] * y + rot[j, i, 2] * z) * angle


@njit(cache=True, nogil=True)
def _world(rot: _Array, pos: _Array, joint: _Ints, local: _Array, out: _Array) -> None:
    for g in range(joint.size):
        j = joint[g]
        for i in range(3):
            out[g, i] = (
                pos[j, i]
                + rot[j, i, 0] * local[g, 0]
                + rot[j, i, 1] * local[g, 1]
                + rot[j, i, 2] * local[g, 2]
            )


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


@njit(cache=True, nogil=True)
def _compose(
    rot_a: _Array, pos_a: _Array, rot_b: _Array, pos_b: _Array, out_rot: _Array, out_pos: _Array
) -> None:
    """``out`` = a · b for placements (rotation, translation): b given in a's frame."""
    for i in range(3):
        out_pos[i] = (
            pos_a[i] + rot_a[i, 0] * pos_b[0] + rot_a[i, 1] * pos_b[1] + rot_a[i, 2] * pos_b[2]
        )
        for k in range(3):
            out_rot[i, k] = (
                rot_a[i, 0] * rot_b[0, k] + rot_a[i, 1] * rot_b[1, k] + rot_a[i, 2] * rot_b[2, k]
            )


@njit(cache=True, nogil=True)
def _frame(
    g: int, framed: NDArray[np.bool_], rot: _Array, pos: _Array, joint: _Ints,
    rot0: _Array, pos0: _Array, out_rot: _Array, out_pos: _Array,
) -> None:  # fmt: skip
    """Geometry ``g``'s world rotation and centre, once per state (``framed``)."""
    if not framed[g]:
        j = joint[g]
        _compose(rot[j], pos[j], rot0[g], pos0[g], out_rot[g], out_pos[g])
        framed[g] = True


@njit(cache=True, nogil=True)
def margin_bounds(
    qs: _Array, model: tuple, padding: _Array, tight_below_m: float, out: _Array
) -> None:
    """Lower bounds ``out`` (N, pairs) of every checked pair's margin at the states ``qs``.

    ``model`` = (joints, geometries, shapes, spheres, bodies, obstacles): ``joints`` as
    :class:`JointArrays` (parents, q index, rotation, translation, axis, kind);
    ``geometries`` = (joint, centre, radius, self pairs (P, 2)): one sphere per robot
    geometry; ``shapes`` = (kind, rotation, translation, size) of each robot geometry in its
    joint's frame (kinds as the obstacles', 3 for a shape without a separating-axis bound);
    ``spheres`` = (joint, centre, radius, first sphere of each geometry + end); ``bodies`` =
    (centre, radius) of one sphere around each joint's geometries (radius < 0: none);
    ``obstacles`` = (kind, rotation, translation, size). Pairs: self pairs, then (robot
    geometry, obstacle) row-major; ``padding`` per pair.

    Coarse to fine, as far as a pair is near: a body's sphere, then the geometry's sphere,
    then its split spheres, then the separating-axis bound (:func:`separation`). A pair
    whose margin is at least ``tight_below_m`` keeps the first bound that says so: such a
    pair is not the one that decides a motion check.
    """
    joints, geometries, shapes, spheres, bodies, obstacles = model
    g_joint, g_centre, g_radius, self_pairs = geometries
    g_kind, g_rot0, g_pos0, g_size = shapes
    s_joint, s_centre, s_radius, s_start = spheres
    b_centre, b_radius = bodies
    o_kind, o_rot, o_pos, o_size = obstacles
    n_joints = joints[0].size
    rot = np.empty((n_joints, 3, 3))
    pos = np.empty((n_joints, 3))
    fixed = np.empty((3, 3))
    gw = np.empty((g_joint.size, 3))
    sw = np.empty((s_joint.size, 3))
    bw = np.empty((n_joints, 3))
    g_rot = np.empty((g_joint.size, 3, 3))
    g_pos = np.empty((g_joint.size, 3))
    scratch = np.empty(3)
    n_self = self_pairs.shape[0]
    n_obs = o_kind.size
    n_robot = s_start.size - 1
    body_gap = np.empty((n_joints, max(n_obs, 1)))
    framed = np.zeros(g_joint.size, dtype=np.bool_)
    joint_index = np.arange(n_joints)
    for n in range(qs.shape[0]):
        _placements(qs[n], joints, rot, pos, fixed)
        _world(rot, pos, g_joint, g_centre, gw)
        # A geometry's frame and split spheres only when a pair of it gets that far.
        framed[:] = False
        for k in range(n_self):
            a, b = self_pairs[k, 0], self_pairs[k, 1]
            d0, d1, d2 = gw[a, 0] - gw[b, 0], gw[a, 1] - gw[b, 1], gw[a, 2] - gw[b, 2]
            gap = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2) - g_radius[a] - g_radius[b]
            if gap - padding[k] < tight_below_m and g_kind[a] < 3 and g_kind[b] < 3:
                _frame(a, framed, rot, pos, g_joint, g_rot0, g_pos0, g_rot, g_pos)
                _frame(b, framed, rot, pos, g_joint, g_rot0, g_pos0, g_rot, g_pos)
                gap = max(gap, separation(
                    g_kind[a], g_rot[a], g_pos[a], g_size[a],
                    g_kind[b], g_rot[b], g_pos[b], g_size[b], scratch,
                ))  # fmt: skip
            out[n, k] = gap - padding[k]
        if n_obs == 0:
            continue
        _world(rot, pos, joint_index, b_centre, bw)
        for j in range(n_joints):
            for o in range(n_obs):
                body_gap[j, o] = np.inf
                if b_radius[j] >= 0.0:
                    d = _obstacle_distance(o_kind[o], o_rot[o], o_pos[o], o_size[o], bw[j])
                    body_gap[j, o] = d - b_radius[j]
        for g in range(n_robot):
            j = g_joint[g]
            placed = False
            for o in range(n_obs):
                k = n_self + g * n_obs + o
                best = body_gap[j, o]
                if best - padding[k] < tight_below_m:
                    best = max(best, _obstacle_distance(
                        o_kind[o], o_rot[o], o_pos[o], o_size[o], gw[g]) - g_radius[g]
                    )  # fmt: skip
                if best - padding[k] < tight_below_m:
                    if not placed:
                        for s in range(s_start[g], s_start[g + 1]):
                            for i in range(3):
                                sw[s, i] = (
                                    pos[j, i]
                                    + rot[j, i, 0] * s_centre[s, 0]
                                    + rot[j, i, 1] * s_centre[s, 1]
                                    + rot[j, i, 2] * s_centre[s, 2]
                                )
                        placed = True
                    fine = np.inf
                    for s in range(s_start[g], s_start[g + 1]):
                        d = _obstacle_distance(o_kind[o], o_rot[o], o_pos[o], o_size[o], sw[s])
                        fine = min(fine, d - s_radius[s])
                    best = max(best, fine)
                if best - padding[k] < tight_below_m and g_kind[g] < 3:
                    _frame(g, framed, rot, pos, g_joint, g_rot0, g_pos0, g_rot, g_pos)
                    best = max(best, separation(
                        g_kind[g], g_rot[g], g_pos[g], g_size[g],
                        o_kind[o], o_rot[o], o_pos[o], o_size[o], scratch,
                    ))  # fmt: skip
                out[n, k] = best - padding[k]
