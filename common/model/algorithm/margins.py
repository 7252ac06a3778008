"""Static torque margins of an arm: worst-case holding torques against the actuators.

For each joint, :func:`torque_margins` finds the worst-case holding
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
from numpy.typing import NDArray

from common.model.algorithm.dynamics import ArmDynamics, batch_joint_placements, dynamics_of
from common.model.dh import _cross  # the package's one fast row-wise cross product
from common.model.robot import Robot

__all__ = ["JointMargin", "TorqueMargins", "torque_margins"]

_Array = NDArray[np.float64]


def _batch_gravity(arm: ArmDynamics | Robot, q: _Array, gravity: _Array) -> tuple[_Array, _Array]:
    """g0 (N, n) of the bare arm and gp (N, n) of a 1 kg point mass at the tool."""
    model = arm.model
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
    tool = model.frames[arm.tool_frame_id]
    tj = tool.parentJoint
    tool_pos = np.einsum("nab,b->na", rot[:, tj], tool.placement.translation) + pos[:, tj]
    gp = -np.einsum("nja,nja->nj", axes, _cross(tool_pos[:, None] - origins, gravity))
    gp[:, tj:] = 0.0  # joints beyond the tool's body (none in a serial arm) carry nothing
    return g0, gp


def _stretched_poses(dyn: ArmDynamics, gravity: _Array, seed: int) -> _Array:
    lower, upper = dyn.model.lowerPositionLimit, dyn.model.upperPositionLimit
    levels = [0.0, math.pi / 2, math.pi, -math.pi / 2]
    n = dyn.nq
    # Turning the whole arm about a vertical first axis changes no holding torque.
    axis_1 = dyn.model.jointPlacements[1].rotation[:, 2]
    free = 1 if np.linalg.norm(np.cross(axis_1, gravity)) < 1e-9 * np.linalg.norm(gravity) else 0
    if n - free <= 6:
        m = n - free  # 0 for a lone vertical joint: one pose, the zero one
        grid = np.array(list(itertools.product(levels, repeat=m)), dtype=float).reshape(
            len(levels) ** m, m
        )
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


def _refine(q: _Array, joint: int, model: pin.Model, data: pin.Data, steps: int) -> _Array:
    """Projected gradient ascent of g_j(q)^2 within the limits, from q."""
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
    arm: ArmDynamics | Robot,
    payload_kg: float = 0.0,
    *,
    random_samples: int = 512,
    seed: int = 0,
    refine_steps: int = 12,
    gravity_m_s2: Seq[float] | None = None,
) -> TorqueMargins:
    """Worst-case holding torque per joint vs nominal and peak, and the epsilon rule beside it.

    ``gravity_m_s2`` None: the arm's own (an :class:`ArmDynamics`'s, or upright)."""
    dyn = dynamics_of(arm, gravity_m_s2)
    model, data = dyn.with_payload(payload_kg)
    gravity = np.array(dyn.gravity_m_s2)
    lower, upper = dyn.model.lowerPositionLimit, dyn.model.upperPositionLimit
    rng = np.random.default_rng(seed)
    poses = np.vstack(
        [
            _stretched_poses(dyn, gravity, seed),
            rng.uniform(lower, upper, (random_samples, dyn.nq)),
        ]
    )
    g0, gp = _batch_gravity(dyn, poses, gravity)
    tau = np.abs(g0 + payload_kg * gp)
    worst_idx = tau.argmax(axis=0)
    refined = np.array(
        [_refine(poses[worst_idx[j]], j, model, data, refine_steps) for j in range(dyn.nq)]
    )
    poses = np.vstack([poses, refined])
    r0, rp = _batch_gravity(dyn, refined, gravity)
    g0, gp = np.vstack([g0, r0]), np.vstack([gp, rp])
    tau = np.abs(g0 + payload_kg * gp)
    worst_idx = tau.argmax(axis=0)

    units = dyn.kinematics.units
    kinds = [u.unit.kind for u in units]
    joints = []
    for j, unit in enumerate(units):
        act = unit.actuator
        worst = float(tau[worst_idx[j], j])
        same = sum(1 for k in kinds[j:] if k == kinds[j])
        joints.append(
            JointMargin(
                joint=dyn.kinematics.joint_names[j],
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
