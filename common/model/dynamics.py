"""Rigid-body dynamics of an arm through pinocchio, and static torque margins.

Dynamics: :func:`mass_matrix` (CRBA), :func:`rnea` (inverse dynamics),
:func:`gravity_torque` and :func:`center_of_mass`, all with an optional payload in kg
at the tool frame (a point mass) and a gravity vector in the base frame (default
``(0, 0, -9.81)``: the base is mounted upright). They work on a copy of the robot's
model, so the :class:`~common.model.robot.Robot` is never changed.

Static torque margins (:func:`torque_margins`): for each joint, the worst-case holding
torque ``|g_j(q)|`` over

* the stretched-out poses: every joint at 0, +90, 180 (clamped to the limit) or -90
  degrees, all combinations for up to 6 joints (4**6 = 4,096 poses; joint 1 stays at 0
  when its axis is vertical, since turning about it changes no holding torque);
* a deterministic sample of ``random_samples`` poses, uniform within the limits, seeded;
* then a few steps of projected gradient ascent on ``g_j(q)**2`` from the worst pose
  found (pinocchio's gravity derivatives), which can only raise the estimate.

This is a sampled lower bound on the true maximum, close to it for the smooth,
low-dimensional gravity landscape of these arms. Gravity torque is linear in the
payload, ``g(q, m) = g0(q) + m * gp(q)``, so the largest payload that keeps every joint
under its nominal torque over the same poses is exact for that pose set.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence as Seq
from dataclasses import dataclass

import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike, NDArray

from common.model.robot import Robot

__all__ = [
    "GRAVITY_M_S2",
    "JointMargin",
    "TorqueMargins",
    "batch_joint_placements",
    "center_of_mass",
    "dynamic_model",
    "gravity_torque",
    "mass_matrix",
    "rnea",
    "torque_margins",
]

GRAVITY_M_S2 = (0.0, 0.0, -9.81)
_Array = NDArray[np.float64]


def dynamic_model(
    robot: Robot, payload_kg: float = 0.0, gravity_m_s2: ArrayLike = GRAVITY_M_S2
) -> tuple[pin.Model, pin.Data]:
    """A copy of the model with ``payload_kg`` as a point mass at the tool, and gravity set."""
    if not math.isfinite(payload_kg) or payload_kg < 0:
        raise ValueError(f"payload {payload_kg!r} kg: expected a finite mass >= 0")
    model = pin.Model(robot.model)
    g = np.asarray(gravity_m_s2, dtype=float).reshape(3)
    model.gravity = pin.Motion(g, np.zeros(3))
    if payload_kg > 0:
        tool = model.frames[robot.tool_frame_id]
        point = pin.Inertia(payload_kg, tool.placement.translation, np.zeros((3, 3)))
        model.inertias[tool.parentJoint] = model.inertias[tool.parentJoint] + point
    return model, model.createData()


def _q(robot: Robot, q: ArrayLike) -> _Array:
    arr = np.asarray(q, dtype=float).reshape(-1)
    if arr.shape != (robot.nq,):
        raise ValueError(f"q has {arr.size} values: expected {robot.nq} (one per joint)")
    return arr


def mass_matrix(robot: Robot, q: ArrayLike, payload_kg: float = 0.0) -> _Array:
    """Joint-space inertia matrix M(q), symmetric (n, n), kg m^2."""
    model, data = dynamic_model(robot, payload_kg)
    m = pin.crba(model, data, _q(robot, q))
    return np.asarray(np.triu(m) + np.triu(m, 1).T)


def rnea(
    robot: Robot,
    q: ArrayLike,
    v: ArrayLike,
    a: ArrayLike,
    payload_kg: float = 0.0,
    gravity_m_s2: ArrayLike = GRAVITY_M_S2,
) -> _Array:
    """Inverse dynamics: tau = M(q) a + C(q, v) v + g(q), N m."""
    model, data = dynamic_model(robot, payload_kg, gravity_m_s2)
    return np.asarray(pin.rnea(model, data, _q(robot, q), _q(robot, v), _q(robot, a))).copy()


def gravity_torque(
    robot: Robot, q: ArrayLike, payload_kg: float = 0.0, gravity_m_s2: ArrayLike = GRAVITY_M_S2
) -> _Array:
    """Holding torque g(q) per joint, N m (what the actuators must supply at rest)."""
    model, data = dynamic_model(robot, payload_kg, gravity_m_s2)
    return np.asarray(pin.computeGeneralizedGravity(model, data, _q(robot, q))).copy()


def center_of_mass(robot: Robot, q: ArrayLike, payload_kg: float = 0.0) -> tuple[float, _Array]:
    """Total mass (kg) and centre of mass (m, base frame) at q, base-fixed parts included.

    (``pin.centerOfMass`` leaves out the universe body, which here carries unit 1's twist
    unit, input casing and actuator.)
    """
    model, data = dynamic_model(robot, payload_kg)
    pin.forwardKinematics(model, data, _q(robot, q))
    masses = np.array([model.inertias[j].mass for j in range(model.njoints)])
    points = np.array([data.oMi[j].act(model.inertias[j].lever) for j in range(model.njoints)])
    total = float(masses.sum())
    return total, masses @ points / total


def batch_joint_placements(model: pin.Model, q: _Array) -> tuple[_Array, _Array]:
    """Rotation (N, njoints, 3, 3) and translation (N, njoints, 3) of every joint, base frame.

    For the serial revolute-z chains of :mod:`common.model.urdf`: one batched product per joint
    replaces N calls of ``pin.forwardKinematics`` (tests hold the two equal).
    """
    n = q.shape[0]
    rot = np.empty((n, model.njoints, 3, 3))
    pos = np.empty((n, model.njoints, 3))
    rot[:, 0], pos[:, 0] = np.eye(3), 0.0
    for j in range(1, model.njoints):
        placement, parent = model.jointPlacements[j], model.parents[j]
        c, s = np.cos(q[:, j - 1])[:, None], np.sin(q[:, j - 1])[:, None]
        # oRj = oRparent * R0 * Rz(q): a constant product (one 2-D GEMM), then the spin.
        fixed = (rot[:, parent].reshape(-1, 3) @ placement.rotation).reshape(n, 3, 3)
        rot[:, j, :, 0] = c * fixed[:, :, 0] + s * fixed[:, :, 1]
        rot[:, j, :, 1] = c * fixed[:, :, 1] - s * fixed[:, :, 0]
        rot[:, j, :, 2] = fixed[:, :, 2]
        pos[:, j] = pos[:, parent] + rot[:, parent] @ placement.translation
    return rot, pos


def _cross(u: _Array, w: _Array) -> _Array:
    """u x w over the last axis (np.cross is several times slower on small rows)."""
    out = np.empty(np.broadcast_shapes(u.shape, w.shape))
    out[..., 0] = u[..., 1] * w[..., 2] - u[..., 2] * w[..., 1]
    out[..., 1] = u[..., 2] * w[..., 0] - u[..., 0] * w[..., 2]
    out[..., 2] = u[..., 0] * w[..., 1] - u[..., 1] * w[..., 0]
    return out


def _batch_gravity(robot: Robot, q: _Array, gravity: _Array) -> tuple[_Array, _Array]:
    """g0 (N, n) of the bare arm and gp (N, n) of a 1 kg point mass at the tool."""
    model = robot.model
    rot, pos = batch_joint_placements(model, q)
    masses = np.array([model.inertias[j].mass for j in range(model.njoints)])
    levers = np.array([model.inertias[j].lever for j in range(model.njoints)])
    com = np.einsum("njab,jb->nja", rot, levers) + pos  # (N, njoints, 3)
    # Subtree sums of a serial chain: bodies j..n.
    moment = np.cumsum((masses[:, None] * com)[:, ::-1], axis=1)[:, ::-1]
    mass_below = np.cumsum(masses[::-1])[::-1]
    axes = rot[:, 1:, :, 2]
    origins = pos[:, 1:]
    lever_arm = moment[:, 1:] - mass_below[None, 1:, None] * origins
    g0 = -np.einsum("nja,nja->nj", axes, _cross(lever_arm, gravity))
    tool = model.frames[robot.tool_frame_id]
    tj = tool.parentJoint
    tool_pos = np.einsum("nab,b->na", rot[:, tj], tool.placement.translation) + pos[:, tj]
    gp = -np.einsum("nja,nja->nj", axes, _cross(tool_pos[:, None] - origins, gravity))
    gp[:, tj:] = 0.0  # joints beyond the tool's body (none in a serial arm) carry nothing
    return g0, gp


def _stretched_poses(robot: Robot, gravity: _Array, seed: int) -> _Array:
    lower, upper = robot.model.lowerPositionLimit, robot.model.upperPositionLimit
    levels = [0.0, math.pi / 2, math.pi, -math.pi / 2]
    n = robot.nq
    # Turning the whole arm about a vertical first axis changes no holding torque.
    axis_1 = robot.model.jointPlacements[1].rotation[:, 2]
    free = 1 if np.linalg.norm(np.cross(axis_1, gravity)) < 1e-9 * np.linalg.norm(gravity) else 0
    if n - free <= 6:
        grid = np.array(list(itertools.product(levels, repeat=n - free))).reshape(-1, n - free)
    else:  # 4**n is too many: a seeded subset of the same grid
        grid = np.random.default_rng(seed + 1).choice(levels, size=(4096, n - free))
    grid = np.hstack([np.zeros((grid.shape[0], free)), grid])
    return np.clip(grid, lower, upper)


@dataclass(frozen=True, slots=True)
class JointMargin:
    """One joint's static check. Torques in N m; a margin is ``1 - worst/limit``."""

    joint: str
    kind: str
    worst_torque_nm: float
    worst_q_rad: tuple[float, ...]
    nominal_nm: float
    peak_nm: float
    margin_nominal: float
    margin_peak: float
    epsilon: int
    same_kind_from_here: int  # modules of this kind from this joint to the tip, itself included
    epsilon_ok: bool

    @property
    def torque_ok(self) -> bool:
        return self.worst_torque_nm <= self.nominal_nm

    @property
    def disagreement(self) -> str | None:
        """Where the epsilon rule and the torque check give different answers."""
        if self.epsilon_ok and not self.torque_ok:
            return (
                f"{self.joint}: the epsilon rule allows it, but the worst holding torque "
                f"{self.worst_torque_nm:.2f} N m exceeds the nominal {self.nominal_nm:g} N m"
            )
        if not self.epsilon_ok and self.torque_ok:
            return (
                f"{self.joint}: the epsilon rule forbids it ({self.same_kind_from_here} "
                f"{self.kind} modules > epsilon={self.epsilon}), but the worst holding torque "
                f"{self.worst_torque_nm:.2f} N m is within the nominal {self.nominal_nm:g} N m"
            )
        return None


@dataclass(frozen=True, slots=True)
class TorqueMargins:
    payload_kg: float
    joints: tuple[JointMargin, ...]
    max_payload_kg: float | None  # None: over nominal even without payload
    poses: int

    @property
    def ok_nominal(self) -> bool:
        return all(j.torque_ok for j in self.joints)

    @property
    def ok_peak(self) -> bool:
        return all(j.worst_torque_nm <= j.peak_nm for j in self.joints)

    @property
    def disagreements(self) -> tuple[str, ...]:
        return tuple(d for j in self.joints if (d := j.disagreement) is not None)


def _refine(robot: Robot, q: _Array, joint: int, model: pin.Model, steps: int) -> _Array:
    """Projected gradient ascent of g_j(q)^2 within the limits, from q."""
    data = model.createData()
    lower, upper = model.lowerPositionLimit, model.upperPositionLimit
    best = q.copy()
    best_val = abs(pin.computeGeneralizedGravity(model, data, best)[joint])
    step = 0.2
    for _ in range(steps):
        tau = pin.computeGeneralizedGravity(model, data, best)[joint]
        grad = np.sign(tau) * pin.computeGeneralizedGravityDerivatives(model, data, best)[joint]
        norm = float(np.linalg.norm(grad))
        if norm < 1e-12:
            break
        trial = np.clip(best + step * grad / norm, lower, upper)
        val = abs(pin.computeGeneralizedGravity(model, data, trial)[joint])
        if val > best_val:
            best, best_val = trial, val
        else:
            step *= 0.5
    return best


def torque_margins(
    robot: Robot,
    payload_kg: float = 0.0,
    *,
    random_samples: int = 512,
    seed: int = 0,
    refine_steps: int = 12,
    gravity_m_s2: Seq[float] = GRAVITY_M_S2,
) -> TorqueMargins:
    """Worst-case holding torque per joint vs nominal and peak, and the epsilon rule beside it."""
    model, _ = dynamic_model(robot, payload_kg, gravity_m_s2)
    gravity = np.asarray(gravity_m_s2, dtype=float)
    lower, upper = robot.model.lowerPositionLimit, robot.model.upperPositionLimit
    rng = np.random.default_rng(seed)
    poses = np.vstack(
        [
            _stretched_poses(robot, gravity, seed),
            rng.uniform(lower, upper, (random_samples, robot.nq)),
        ]
    )
    g0, gp = _batch_gravity(robot, poses, gravity)
    tau = np.abs(g0 + payload_kg * gp)
    worst_idx = tau.argmax(axis=0)
    refined = np.array(
        [_refine(robot, poses[worst_idx[j]], j, model, refine_steps) for j in range(robot.nq)]
    )
    poses = np.vstack([poses, refined])
    r0, rp = _batch_gravity(robot, refined, gravity)
    g0, gp = np.vstack([g0, r0]), np.vstack([gp, rp])
    tau = np.abs(g0 + payload_kg * gp)
    worst_idx = tau.argmax(axis=0)

    units = robot.kinematics.units
    kinds = [u.unit.kind for u in units]
    joints = []
    for j, unit in enumerate(units):
        act = unit.actuator
        worst = float(tau[worst_idx[j], j])
        same = sum(1 for k in kinds[j:] if k == kinds[j])
        joints.append(
            JointMargin(
                joint=robot.kinematics.joint_names[j],
                kind=kinds[j],
                worst_torque_nm=worst,
                worst_q_rad=tuple(float(x) for x in poses[worst_idx[j]]),
                nominal_nm=act.nominal_torque_nm,
                peak_nm=act.peak_torque_nm,
                margin_nominal=1.0 - worst / act.nominal_torque_nm,
                margin_peak=1.0 - worst / act.peak_torque_nm,
                epsilon=act.epsilon,
                same_kind_from_here=same,
                epsilon_ok=same <= act.epsilon,
            )
        )
    nominal = np.array([u.actuator.nominal_torque_nm for u in units])
    return TorqueMargins(
        payload_kg=payload_kg,
        joints=tuple(joints),
        max_payload_kg=_max_payload(g0, gp, nominal),
        poses=int(poses.shape[0]),
    )


def _max_payload(g0: _Array, gp: _Array, limit: _Array) -> float | None:
    """Largest m >= 0 with |g0 + m gp| <= limit at every pose and joint (inf if unbounded)."""
    if (np.abs(g0) > limit).any():
        return None
    with np.errstate(divide="ignore", invalid="ignore"):
        up = np.where(gp > 0, (limit - g0) / gp, np.inf)
        down = np.where(gp < 0, (-limit - g0) / gp, np.inf)
    return float(min(up.min(), down.min()))
