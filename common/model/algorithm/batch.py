"""Inverse dynamics of many states at once, for the serial revolute-z chains of moirs' models.

A timed trajectory is checked for torque at every sample: hundreds of states per plan. One
``pin.rnea`` call per state costs a binding call and a Python loop each (2-3 ms for 550
six-joint states here); the compiled loop below (numba) runs the same Newton-Euler passes
(Featherstone's RNEA, in each joint's own frame, as pinocchio does) over every state in one
call: 0.3-0.6 ms for the same states. ``tests/planner/test_planner_kernels.py`` holds it equal to
``pin.rnea`` to 1e-9 N·m on the benchmark arms, with and without a payload body.

Symbols as in pinocchio: for joint ``i`` with parent ``p``, ``liMi`` = placement · Rz(q_i);
spatial motions are (linear, angular) at the joint's origin, in its frame; the base moves
with ``-gravity`` so that gravity needs no term of its own.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pinocchio as pin
from numpy.typing import NDArray

from common.model.algorithm.jit import njit

__all__ = ["ChainArrays", "batch_rnea", "chain_arrays", "is_revolute_z_chain"]

_Array = NDArray[np.float64]
_Ints = NDArray[np.int64]


def is_revolute_z_chain(model: pin.Model) -> bool:
    """Whether every joint of ``model`` is a 1-DoF revolute joint about its own z axis."""
    return model.nq == model.nv == model.njoints - 1 and all(
        model.joints[j].shortname() == "JointModelRZ" for j in range(1, model.njoints)
    )


@njit(cache=True, nogil=True)
def _rnea_loop(
    parents: _Ints,
    rotation: _Array,
    translation: _Array,
    mass: _Array,
    lever: _Array,
    inertia: _Array,
    gravity: _Array,
    q: _Array,
    v: _Array,
    a: _Array,
    tau: _Array,
) -> None:
    """RNEA of every row of ``q, v, a`` into ``tau``; joint i (1..) turns ``q[:, i - 1]``."""
    nj = parents.size
    w, vl, dw, al = np.empty((nj, 3)), np.empty((nj, 3)), np.empty((nj, 3)), np.empty((nj, 3))
    f, n_ = np.empty((nj, 3)), np.empty((nj, 3))
    rot = np.empty((nj, 3, 3))  # parent from joint: placement rotation · Rz(q)
    x, y = np.empty(3), np.empty(3)
    for row in range(q.shape[0]):
        for k in range(3):
            w[0, k] = vl[0, k] = dw[0, k] = 0.0
            al[0, k] = -gravity[k]
        for i in range(1, nj):
            p = parents[i]
            c, s = math.cos(q[row, i - 1]), math.sin(q[row, i - 1])
            for r in range(3):
                r0, r1 = rotation[i, r, 0], rotation[i, r, 1]
                rot[i, r, 0] = c * r0 + s * r1
                rot[i, r, 1] = c * r1 - s * r0
                rot[i, r, 2] = rotation[i, r, 2]
            t = translation[i]
            # x = v_p + w_p × t, y = dv_p + dw_p × t (the parent's motion at this origin)
            x[0] = vl[p, 0] + w[p, 1] * t[2] - w[p, 2] * t[1]
            x[1] = vl[p, 1] + w[p, 2] * t[0] - w[p, 0] * t[2]
            x[2] = vl[p, 2] + w[p, 0] * t[1] - w[p, 1] * t[0]
            y[0] = al[p, 0] + dw[p, 1] * t[2] - dw[p, 2] * t[1]
            y[1] = al[p, 1] + dw[p, 2] * t[0] - dw[p, 0] * t[2]
            y[2] = al[p, 2] + dw[p, 0] * t[1] - dw[p, 1] * t[0]
            for k in range(3):  # rotate into the joint's frame: rotᵀ ·
                w[i, k] = rot[i, 0, k] * w[p, 0] + rot[i, 1, k] * w[p, 1] + rot[i, 2, k] * w[p, 2]
                dw[i, k] = (
                    rot[i, 0, k] * dw[p, 0] + rot[i, 1, k] * dw[p, 1] + rot[i, 2, k] * dw[p, 2]
                )
                vl[i, k] = rot[i, 0, k] * x[0] + rot[i, 1, k] * x[1] + rot[i, 2, k] * x[2]
                al[i, k] = rot[i, 0, k] * y[0] + rot[i, 1, k] * y[1] + rot[i, 2, k] * y[2]
            qd, qdd = v[row, i - 1], a[row, i - 1]
            w[i, 2] += qd
            # + S q̈ + v × S q̇, with S the angular z axis
            dw[i, 0] += w[i, 1] * qd
            dw[i, 1] -= w[i, 0] * qd
            dw[i, 2] += qdd
            al[i, 0] += vl[i, 1] * qd
            al[i, 1] -= vl[i, 0] * qd
            # the body's force: f = I a + v ×* I v
            m, cx, cy, cz = mass[i], lever[i, 0], lever[i, 1], lever[i, 2]
            wx, wy, wz = w[i, 0], w[i, 1], w[i, 2]
            hx = m * (vl[i, 0] + wy * cz - wz * cy)
            hy = m * (vl[i, 1] + wz * cx - wx * cz)
            hz = m * (vl[i, 2] + wx * cy - wy * cx)
            ax_ = m * (al[i, 0] + dw[i, 1] * cz - dw[i, 2] * cy)
            ay_ = m * (al[i, 1] + dw[i, 2] * cx - dw[i, 0] * cz)
            az_ = m * (al[i, 2] + dw[i, 0] * cy - dw[i, 1] * cx)
            ii = inertia[i]
            gx = ii[0, 0] * wx + ii[0, 1] * wy + ii[0, 2] * wz + cy * hz - cz * hy
            gy = ii[1, 0] * wx + ii[1, 1] * wy + ii[1, 2] * wz + cz * hx - cx * hz
            gz = ii[2, 0] * wx + ii[2, 1] * wy + ii[2, 2] * wz + cx * hy - cy * hx
            f[i, 0] = ax_ + wy * hz - wz * hy
            f[i, 1] = ay_ + wz * hx - wx * hz
            f[i, 2] = az_ + wx * hy - wy * hx
            vx, vy, vz = vl[i, 0], vl[i, 1], vl[i, 2]
            for k in range(3):
                n_[i, k] = ii[k, 0] * dw[i, 0] + ii[k, 1] * dw[i, 1] + ii[k, 2] * dw[i, 2]
            n_[i, 0] += cy * az_ - cz * ay_ + wy * gz - wz * gy + vy * hz - vz * hy
            n_[i, 1] += cz * ax_ - cx * az_ + wz * gx - wx * gz + vz * hx - vx * hz
            n_[i, 2] += cx * ay_ - cy * ax_ + wx * gy - wy * gx + vx * hy - vy * hx
        for i in range(nj - 1, 0, -1):
            tau[row, i - 1] = n_[i, 2]
            p = parents[i]
            if p == 0:
                continue
            t = translation[i]
            for k in range(3):  # into the parent's frame: rot ·
                x[k] = rot[i, k, 0] * f[i, 0] + rot[i, k, 1] * f[i, 1] + rot[i, k, 2] * f[i, 2]
                y[k] = rot[i, k, 0] * n_[i, 0] + rot[i, k, 1] * n_[i, 1] + rot[i, k, 2] * n_[i, 2]
            f[p, 0] += x[0]
            f[p, 1] += x[1]
            f[p, 2] += x[2]
            n_[p, 0] += y[0] + t[1] * x[2] - t[2] * x[1]
            n_[p, 1] += y[1] + t[2] * x[0] - t[0] * x[2]
            n_[p, 2] += y[2] + t[0] * x[1] - t[1] * x[0]


@dataclass(frozen=True)
class ChainArrays:
    """A revolute-z chain as the flat arrays of the compiled recursion; index 0 the universe."""

    parents: _Ints
    rotation: _Array
    translation: _Array
    mass: _Array
    lever: _Array
    inertia: _Array
    gravity: _Array


def chain_arrays(model: pin.Model) -> ChainArrays:
    """The joints and bodies of ``model`` (a revolute-z chain) as arrays."""
    if not is_revolute_z_chain(model):
        raise ValueError(
            "batch_rnea needs 1-DoF revolute-z joints, got "
            + ", ".join(model.joints[j].shortname() for j in range(1, model.njoints))
        )
    nj = model.njoints
    return ChainArrays(
        parents=np.array(model.parents, dtype=np.int64),
        rotation=np.array([model.jointPlacements[j].rotation for j in range(nj)]),
        translation=np.array([model.jointPlacements[j].translation for j in range(nj)]),
        mass=np.array([model.inertias[j].mass for j in range(nj)]),
        lever=np.array([model.inertias[j].lever for j in range(nj)]),
        inertia=np.array([model.inertias[j].inertia for j in range(nj)]),
        gravity=np.array(model.gravity.linear, dtype=float),
    )


def batch_rnea(chain: ChainArrays, q: _Array, v: _Array, a: _Array) -> _Array:
    """Joint torques (N, nv), N·m, of the states ``q``, ``v``, ``a`` (N, nq) each: ``pin.rnea``
    of every row, with the model's gravity."""
    q, v, a = (np.ascontiguousarray(np.atleast_2d(x), dtype=float) for x in (q, v, a))
    tau = np.empty_like(q)
    c = chain
    _rnea_loop(
        c.parents, c.rotation, c.translation, c.mass, c.lever, c.inertia, c.gravity, q, v, a, tau
    )
    return tau
