"""The collision checker's lower bounds, compiled (numba): FK and every pair's bound per state.

:class:`services.planner.collision.CollisionChecker` bounds every checked pair's margin
from below with bounding spheres before coal computes exact distances for the close ones.
Over numpy that cost 1-3 ms per batch of states (temporaries for every sphere, obstacle and
state), most of a plan's time; here one compiled loop per state does the joint placements,
the self-pair sphere distances and the sphere-to-box/cylinder/ball distances, with no
temporaries: tens of microseconds per batch. The arithmetic is the numpy version's, so the
bounds are the same numbers (``tests/planner/test_planner.py`` holds them under coal's distances).

Joints are 1-DoF: kind 0 revolute about ``axis``, 1 prismatic along it (joint frame), read
from pinocchio's motion subspace. Obstacle kinds: 0 box (half sides), 1 cylinder along z
(radius, half length), 2 ball (radius).

The distance of a point to an obstacle and the separating-axis bound of two primitives, which
this loop calls per pair, are in :mod:`services.planner.shape_gaps` (:func:`separation` is
re-exported here).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import coal
import numpy as np
import pinocchio as pin
from numpy.typing import NDArray

from common.model.algorithm.jit import njit
from services.planner.shape_gaps import _obstacle_distance, separation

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
