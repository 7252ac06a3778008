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

import numpy as np
import pinocchio as pin
from numpy.typing import NDArray

from common.model.algorithm.jit import njit

__all__ = ["JointArrays", "joint_arrays", "margin_bounds"]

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
        for i in range(3):
            pos[j, i] = (
                pos[p, i]
                + rot[p, i, 0] * pos0[j, 0]
                + rot[p, i, 1] * pos0[j, 1]
                + rot[p, i, 2] * pos0[j, 2]
            )
            for k in range(3):
                rot[j, i, k] = (
                    rot[p, i, 0] * rot0[j, 0, k]
                    + rot[p, i, 1] * rot0[j, 1, k]
                    + rot[p, i, 2] * rot0[j, 2, k]
                )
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
def margin_bounds(
    qs: _Array,
    joints: tuple,
    geometries: tuple,
    spheres: tuple,
    obstacles: tuple,
    padding: _Array,
    out: _Array,
) -> None:
    """Lower bounds ``out`` (N, pairs) of every checked pair's margin at the states ``qs``.

    ``geometries`` = (joint, centre, radius, self pairs (P, 2)): one sphere per robot
    geometry; ``spheres`` = (joint, centre, radius, first sphere of each geometry + end);
    ``obstacles`` = (kind, rotation, translation, size). Pairs: self pairs, then (robot
    geometry, obstacle) row-major; ``padding`` per pair.
    """
    g_joint, g_centre, g_radius, self_pairs = geometries
    s_joint, s_centre, s_radius, s_start = spheres
    o_kind, o_rot, o_pos, o_size = obstacles
    n_joints = joints[0].size
    rot = np.empty((n_joints, 3, 3))
    pos = np.empty((n_joints, 3))
    fixed = np.empty((3, 3))
    gw = np.empty((g_joint.size, 3))
    sw = np.empty((s_joint.size, 3))
    n_self = self_pairs.shape[0]
    n_obs = o_kind.size
    n_robot = s_start.size - 1
    for n in range(qs.shape[0]):
        _placements(qs[n], joints, rot, pos, fixed)
        _world(rot, pos, g_joint, g_centre, gw)
        for k in range(n_self):
            a, b = self_pairs[k, 0], self_pairs[k, 1]
            d0, d1, d2 = gw[a, 0] - gw[b, 0], gw[a, 1] - gw[b, 1], gw[a, 2] - gw[b, 2]
            gap = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
            out[n, k] = gap - g_radius[a] - g_radius[b] - padding[k]
        if n_obs == 0:
            continue
        _world(rot, pos, s_joint, s_centre, sw)
        for g in range(n_robot):
            for o in range(n_obs):
                best = np.inf
                for s in range(s_start[g], s_start[g + 1]):
                    d = _obstacle_distance(o_kind[o], o_rot[o], o_pos[o], o_size[o], sw[s])
                    best = min(best, d - s_radius[s])
                k = n_self + g * n_obs + o
                out[n, k] = best - padding[k]
