"""The compiled inner loop of :mod:`common.model.algorithm.ik` (numba, cached on disk).

One function, :func:`attempts`, runs damped Gauss-Newton descents from seed configurations
in turn over a serial chain given as flat arrays (``IKChain.arrays``): FK, the
world-aligned Jacobian, the error and a Cholesky solve, with scalar loops into
preallocated arrays (3x3 products through numpy allocate, and an allocation costs more
than the product). Joint kinds: 0 revolute, 1 prismatic.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from common.model.algorithm.jit import njit

__all__ = ["attempts"]

_Array = NDArray[np.float64]


@njit(cache=True, fastmath=False, nogil=True)
def _rodrigues(axis: _Array, angle: float, out: _Array) -> None:
    c, s = math.cos(angle), math.sin(angle)
    x, y, z = axis[0], axis[1], axis[2]
    v = 1.0 - c
    out[0, 0] = c + x * x * v
    out[0, 1] = x * y * v - z * s
    out[0, 2] = x * z * v + y * s
    out[1, 0] = y * x * v + z * s
    out[1, 1] = c + y * y * v
    out[1, 2] = y * z * v - x * s
    out[2, 0] = z * x * v - y * s
    out[2, 1] = z * y * v + x * s
    out[2, 2] = c + z * z * v


@njit(cache=True, nogil=True)
def _log3(r: _Array, out: _Array) -> None:
    """Rotation vector of the rotation matrix ``r`` (stable near 0 and near pi)."""
    tr = r[0, 0] + r[1, 1] + r[2, 2]
    cos = min(1.0, max(-1.0, (tr - 1.0) / 2.0))
    angle = math.acos(cos)
    wx, wy, wz = r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]
    if angle < 1e-6:
        out[0], out[1], out[2] = 0.5 * wx, 0.5 * wy, 0.5 * wz
    elif angle < math.pi - 1e-4:
        k = angle / (2.0 * math.sin(angle))
        out[0], out[1], out[2] = k * wx, k * wy, k * wz
    else:  # near pi: the axis from the diagonal, its sign from the skew part
        for i, w in enumerate((wx, wy, wz)):
            d = math.sqrt(max(0.0, (r[i, i] - cos) / (1.0 - cos)))
            out[i] = angle * (-d if w < 0.0 else d)


@njit(cache=True, nogil=True)
def _forward(
    q: _Array, chain: tuple, world_axis: _Array, origin: _Array, r: _Array, p: _Array,
    tmp: _Array, spin: _Array,
) -> None:  # fmt: skip
    """World axes and origins of the chain joints, and the frame's pose (``r``, ``p``), at
    ``q``. Scalar loops into preallocated arrays: 3x3 products through numpy allocate."""
    idx_q, rot0, pos0, axis, kind, frame_rot, frame_pos = chain
    for i in range(3):
        p[i] = 0.0
        for j in range(3):
            r[i, j] = 1.0 if i == j else 0.0
    for k in range(idx_q.size):
        for i in range(3):
            p[i] += r[i, 0] * pos0[k, 0] + r[i, 1] * pos0[k, 1] + r[i, 2] * pos0[k, 2]
        _mul(r, rot0[k], tmp)
        r[:, :] = tmp
        for i in range(3):
            world_axis[k, i] = r[i, 0] * axis[k, 0] + r[i, 1] * axis[k, 1] + r[i, 2] * axis[k, 2]
            origin[k, i] = p[i]
        if kind[k] == 0:
            _rodrigues(axis[k], q[idx_q[k]], spin)
            _mul(r, spin, tmp)
            r[:, :] = tmp
        else:
            for i in range(3):
                p[i] += world_axis[k, i] * q[idx_q[k]]
    for i in range(3):
        p[i] += r[i, 0] * frame_pos[0] + r[i, 1] * frame_pos[1] + r[i, 2] * frame_pos[2]
    _mul(r, frame_rot, tmp)
    r[:, :] = tmp


@njit(cache=True, nogil=True)
def _mul(a: _Array, b: _Array, out: _Array) -> None:
    for i in range(3):
        for j in range(3):
            out[i, j] = a[i, 0] * b[0, j] + a[i, 1] * b[1, j] + a[i, 2] * b[2, j]


@njit(cache=True, nogil=True)
def _jacobian(
    kind: NDArray[np.int64], world_axis: _Array, origin: _Array, tool_pos: _Array, pose: bool,
    jac: _Array,
) -> None:  # fmt: skip
    """The frame's world-aligned Jacobian (rows: position, then rotation when ``pose``)."""
    for k in range(kind.size):
        w = world_axis[k]
        if kind[k] == 0:
            d0, d1, d2 = (
                tool_pos[0] - origin[k, 0],
                tool_pos[1] - origin[k, 1],
                tool_pos[2] - origin[k, 2],
            )
            jac[0, k], jac[1, k], jac[2, k] = (
                w[1] * d2 - w[2] * d1,
                w[2] * d0 - w[0] * d2,
                w[0] * d1 - w[1] * d0,
            )
            if pose:
                jac[3, k], jac[4, k], jac[5, k] = w[0], w[1], w[2]
        else:
            jac[0, k], jac[1, k], jac[2, k] = w[0], w[1], w[2]
            if pose:
                jac[3, k] = jac[4, k] = jac[5, k] = 0.0


@njit(cache=True, nogil=True)
def _solve_damped(jac: _Array, err: _Array, lam: float, a: _Array, y: _Array) -> bool:
    """``y = (J J^T + lam I)^-1 err`` by Cholesky in ``a``; False if not positive definite."""
    rows, cols = jac.shape
    for i in range(rows):
        for j in range(i + 1):
            s = lam if i == j else 0.0
            for k in range(cols):
                s += jac[i, k] * jac[j, k]
            for k in range(j):
                s -= a[i, k] * a[j, k]
            if i == j:
                if s <= 0.0:
                    return False
                a[i, i] = math.sqrt(s)
            else:
                a[i, j] = s / a[j, j]
    for i in range(rows):
        s = err[i]
        for k in range(i):
            s -= a[i, k] * y[k]
        y[i] = s / a[i, i]
    for i in range(rows - 1, -1, -1):
        s = y[i]
        for k in range(i + 1, rows):
            s -= a[k, i] * y[k]
        y[i] = s / a[i, i]
    return True


@njit(cache=True, nogil=True)
def attempts(
    q_seeds: _Array, chain: tuple, goal_rot: _Array, goal_pos: _Array, pose: bool,
    lower: _Array, upper: _Array, tol_m: float, tol_rad: float, max_iterations: int,
    damping: float, best_q: _Array, best: _Array,
) -> tuple[int, int]:  # fmt: skip
    """Descend from each row of ``q_seeds`` in turn; stop at the first converged attempt.

    Returns (attempt index or -1, iterations). ``best_q`` / ``best`` (score, position error,
    orientation error) keep the best configuration seen, the solution if one converged.
    """
    idx_q, kind = chain[0], chain[4]
    n_chain = idx_q.size
    rows = 6 if pose else 3
    world_axis = np.empty((n_chain, 3))
    origin = np.empty((n_chain, 3))
    tool_rot = np.empty((3, 3))
    tool_pos = np.empty(3)
    tmp = np.empty((3, 3))
    spin = np.empty((3, 3))
    relative = np.empty((3, 3))
    jac = np.zeros((rows, n_chain))
    err = np.zeros(rows)
    rvec = np.zeros(3)
    a = np.empty((rows, rows))
    y = np.empty(rows)
    q = np.empty(q_seeds.shape[1])
    iterations = 0
    for attempt in range(q_seeds.shape[0]):
        q[:] = q_seeds[attempt]
        last = np.inf
        stalled = 0
        for _ in range(max_iterations + 1):
            _forward(q, chain, world_axis, origin, tool_rot, tool_pos, tmp, spin)
            for i in range(3):
                err[i] = goal_pos[i] - tool_pos[i]
            pos_err = math.sqrt(err[0] ** 2 + err[1] ** 2 + err[2] ** 2)
            rot_err = 0.0
            if pose:
                _mul(goal_rot, tool_rot.T, relative)
                _log3(relative, rvec)
                for i in range(3):
                    err[3 + i] = rvec[i]
                rot_err = math.sqrt(rvec[0] ** 2 + rvec[1] ** 2 + rvec[2] ** 2)
            score = max(pos_err / tol_m, rot_err / tol_rad)
            inside = True
            for k in range(n_chain):
                if q[idx_q[k]] < lower[idx_q[k]] or q[idx_q[k]] > upper[idx_q[k]]:
                    inside = False
            if inside and score < best[0]:
                best[0], best[1], best[2] = score, pos_err, rot_err
                best_q[:] = q
            if score <= 1.0:
                if inside:
                    return attempt, iterations
                break
            # Progress: the error must halve every few steps, else this attempt is a stall.
            if score < 0.5 * last:
                last, stalled = score, 0
            else:
                stalled += 1
                if stalled > 6:
                    break
            iterations += 1
            _jacobian(kind, world_axis, origin, tool_pos, pose, jac)
            # (J J^T + lambda I) y = e; lambda grows with the squared error.
            if not _solve_damped(jac, err, damping * float(err @ err) + 1e-12, a, y):
                break
            for k in range(n_chain):
                s = 0.0
                for i in range(rows):
                    s += jac[i, k] * y[i]
                j = idx_q[k]
                v = q[j] + s
                if kind[k] == 0:
                    v -= 2.0 * math.pi * math.floor((v + math.pi) / (2.0 * math.pi))
                q[j] = min(upper[j], max(lower[j], v))
    return -1, iterations
