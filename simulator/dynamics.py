"""Rigid-body dynamics of the whole simulated arm: pinocchio ABA plus one position servo per joint.

The arm is the pinocchio model of the current sequence (:func:`common.model.robot.build_robot`), so
gravity, inertia and the coupling between joints come from the same URDF every other service
uses. Each joint module is a decentralised position servo, as on the real KA-series actuators::

    tau_servo = clip(kp * (q_ref - q) + kd * (v_ref - v), -tau_peak, +tau_peak)
    tau       = tau_servo - b * v - tau_c * tanh(v / v_c)          # friction of the gearbox
    a         = ABA(q, v, tau)                                      # with the reflected rotor
    v += a dt;  q += v dt                                           # semi-implicit Euler, 1 kHz

``v_ref`` is the velocity feed-forward of cyclic synchronous position mode (the slope of the
target between two SYNCs). The torque saturates at the actuator's peak torque, so an arm that
is too heavy for its modules cannot hold itself up: it sags until gravity falls below the peak
torque, and the following error grows, as it would on hardware.

Gains (docs/actuator-bus.md §Servo gains). The paper's PID [2, 0, 0.05] is in Kinova's
normalised units: a fraction of the actuator's peak torque per unit of normalised error. We take
one unit of error as :data:`REFERENCE_ERROR_RAD` (0.1 rad), so::

    kp = P * tau_peak / 0.1 rad          H: 610 N m/rad     L: 136 N m/rad
    kd = D * tau_peak / 0.1 rad          H: 15.3 N m s/rad  L: 3.4 N m s/rad

The servo saturates at 0.05 rad (2.9°) of error. The ratio kd/kp = D/P = 25 ms does not
depend on the scale; the scale sets the bandwidth, and 0.1 rad is the one that makes the
paper's ratio close to critically damped (zeta ~ 1) on the default arm's joints, whose
effective inertia is dominated by the reflected rotor inertia. I = 0 as in the paper.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike, NDArray

from common.model.catalogue import Actuator, Catalogue, default_catalogue
from common.model.robot import Robot

__all__ = [
    "ARMATURE_KGM2",
    "COULOMB_FRICTION_NM",
    "DT_S",
    "REFERENCE_ERROR_RAD",
    "VISCOUS_FRICTION_NM_S_RAD",
    "ArmModel",
    "ArmState",
    "JointServo",
    "arm_model",
    "closed_loop",
    "servo_for",
    "step",
    "with_payload",
]

#: integration step of the simulator (1 kHz)
DT_S = 1e-3
#: the error that one normalised unit of Kinova's gains stands for (see the module docstring)
REFERENCE_ERROR_RAD = 0.1
# Estimates (the paper gives none): rotor inertia reflected through the ~100:1 harmonic drive,
# a ~60 mm (H) or ~45 mm (L) frameless motor rotor times the ratio squared.
ARMATURE_KGM2: Mapping[str, float] = {"H": 0.05, "L": 0.015}
# Estimates: harmonic-drive friction, ~10 % of the nominal torque, plus viscous damping.
VISCOUS_FRICTION_NM_S_RAD: Mapping[str, float] = {"H": 1.0, "L": 0.3}
COULOMB_FRICTION_NM: Mapping[str, float] = {"H": 1.2, "L": 0.36}
#: velocity over which Coulomb friction is smoothed: keeps it stable in explicit integration
_COULOMB_SMOOTHING_RAD_S = 0.05


@dataclass(frozen=True, slots=True)
class JointServo:
    """One joint module's position servo, friction and limits, in SI units."""

    kind: str
    kp_nm_rad: float
    kd_nm_s_rad: float
    peak_torque_nm: float
    viscous_nm_s_rad: float
    coulomb_nm: float
    armature_kgm2: float
    position_limit_rad: float
    velocity_limit_rad_s: float

    @property
    def saturation_error_rad(self) -> float:
        """The position error at which the servo alone commands its peak torque."""
        return self.peak_torque_nm / self.kp_nm_rad


def servo_for(
    actuator: Actuator, *, reference_error_rad: float = REFERENCE_ERROR_RAD
) -> JointServo:
    """The servo of an actuator: the paper's normalised PID scaled by its peak torque."""
    if not reference_error_rad > 0:
        raise ValueError(f"reference_error_rad must be > 0, got {reference_error_rad!r}")
    p, _i, d = actuator.pid
    per_unit = actuator.peak_torque_nm / reference_error_rad
    return JointServo(
        kind=actuator.kind,
        kp_nm_rad=p * per_unit,
        kd_nm_s_rad=d * per_unit,
        peak_torque_nm=actuator.peak_torque_nm,
        viscous_nm_s_rad=VISCOUS_FRICTION_NM_S_RAD.get(actuator.kind, 0.0),
        coulomb_nm=COULOMB_FRICTION_NM.get(actuator.kind, 0.0),
        armature_kgm2=ARMATURE_KGM2.get(actuator.kind, 0.0),
        position_limit_rad=actuator.position_limit_rad,
        velocity_limit_rad_s=actuator.velocity_limit_rad_s,
    )


@dataclass(frozen=True)
class ArmModel:
    """The simulated arm: pinocchio model (with armature) and one servo per joint.

    The per-joint arrays are precomputed so that :func:`step` does only vector arithmetic.
    """

    model: pin.Model
    servos: tuple[JointServo, ...]
    kp: NDArray[np.float64] = field(repr=False)
    kd: NDArray[np.float64] = field(repr=False)
    tau_peak: NDArray[np.float64] = field(repr=False)
    viscous: NDArray[np.float64] = field(repr=False)
    coulomb: NDArray[np.float64] = field(repr=False)
    q_limit: NDArray[np.float64] = field(repr=False)

    @property
    def nq(self) -> int:
        return int(self.model.nq)


@dataclass
class ArmState:
    """The simulated arm's state; ``tau`` is the servo torque of the last step (N m)."""

    q: NDArray[np.float64]
    v: NDArray[np.float64]
    tau: NDArray[np.float64]
    data: pin.Data = field(repr=False)
    t_s: float = 0.0

    @classmethod
    def at_rest(cls, arm: ArmModel, q: ArrayLike | None = None) -> ArmState:
        q0 = np.zeros(arm.nq) if q is None else np.array(q, dtype=float)
        if q0.shape != (arm.nq,):
            raise ValueError(f"q has shape {q0.shape}, expected ({arm.nq},)")
        return cls(q0, np.zeros(arm.nq), np.zeros(arm.nq), arm.model.createData())


def arm_model(
    robot: Robot | pin.Model,
    kinds: Sequence[str] | None = None,
    *,
    catalogue: Catalogue | None = None,
    reference_error_rad: float = REFERENCE_ERROR_RAD,
) -> ArmModel:
    """The simulated arm of a robot; ``kinds`` (H/L per joint) default to the robot's sequence."""
    if isinstance(robot, Robot):
        base = robot.model
        kinds = kinds or [unit.kind for unit in robot.sequence.units]
    else:
        base = robot
        if kinds is None:
            raise ValueError("kinds are required when robot is a bare pin.Model")
    if len(kinds) != base.nv:
        raise ValueError(f"{len(kinds)} kinds for a model with {base.nv} joints")
    cat = catalogue or default_catalogue()
    servos = tuple(
        servo_for(cat.actuators[kind], reference_error_rad=reference_error_rad) for kind in kinds
    )
    model = pin.Model(base)  # a copy: the robot's model stays untouched
    model.armature = np.array([s.armature_kgm2 for s in servos])

    def column(name: str) -> NDArray[np.float64]:
        return np.array([getattr(s, name) for s in servos], dtype=float)

    return ArmModel(
        model=model,
        servos=servos,
        kp=column("kp_nm_rad"),
        kd=column("kd_nm_s_rad"),
        tau_peak=column("peak_torque_nm"),
        viscous=column("viscous_nm_s_rad"),
        coulomb=column("coulomb_nm"),
        q_limit=column("position_limit_rad"),
    )


def with_payload(
    arm: ArmModel, mass_kg: float, frame: str = "tool", com_m: ArrayLike = (0.0, 0.0, 0.0)
) -> ArmModel:
    """The same arm carrying a point mass at ``com_m`` in ``frame`` (the tool by default)."""
    if not mass_kg >= 0:
        raise ValueError(f"payload mass must be >= 0 kg, got {mass_kg!r}")
    model = pin.Model(arm.model)
    if not model.existFrame(frame):
        raise ValueError(f"no frame {frame!r} in the model")
    f = model.frames[model.getFrameId(frame)]
    placement = f.placement * pin.SE3(np.eye(3), np.asarray(com_m, dtype=float))
    # A small sphere rather than a point, so the inertia stays positive definite.
    inertia = pin.Inertia.FromSphere(mass_kg, 0.02)
    model.appendBodyToJoint(f.parentJoint, inertia, placement)
    model.armature = arm.model.armature.copy()
    return ArmModel(
        model, arm.servos, arm.kp, arm.kd, arm.tau_peak, arm.viscous, arm.coulomb, arm.q_limit
    )


def step(
    arm: ArmModel,
    state: ArmState,
    q_ref: NDArray[np.float64],
    v_ref: NDArray[np.float64],
    dt_s: float = DT_S,
) -> None:
    """Advance ``state`` by one step of ``dt_s`` with the servos tracking ``(q_ref, v_ref)``.

    Joints at a hard stop (the actuator's position limit) stop dead there.
    """
    q, v = state.q, state.v
    tau = arm.kp * (q_ref - q) + arm.kd * (v_ref - v)
    np.clip(tau, -arm.tau_peak, arm.tau_peak, out=tau)
    friction = arm.viscous * v + arm.coulomb * np.tanh(v * (1.0 / _COULOMB_SMOOTHING_RAD_S))
    a = pin.aba(arm.model, state.data, q, v, tau - friction)
    v += a * dt_s
    q += v * dt_s
    over = np.abs(q) > arm.q_limit
    if over.any():
        np.clip(q, -arm.q_limit, arm.q_limit, out=q)
        v[over] = 0.0
    state.tau = tau
    state.t_s += dt_s


def closed_loop(arm: ArmModel, q: ArrayLike | None = None) -> list[tuple[float, float]]:
    """Per joint, the linearised servo's natural frequency (rad/s) and damping ratio at ``q``.

    Uses the diagonal of the joint-space inertia (rotor included) and the viscous friction: a
    check, not a design tool, that the gains are stable and well damped at 1 kHz.
    """
    q_arr = np.zeros(arm.nq) if q is None else np.asarray(q, dtype=float)
    mass = pin.crba(arm.model, arm.model.createData(), q_arr)
    result = []
    for i in range(arm.nq):
        inertia = float(mass[i, i])
        omega = math.sqrt(arm.kp[i] / inertia)
        zeta = (arm.kd[i] + arm.viscous[i]) / (2.0 * math.sqrt(arm.kp[i] * inertia))
        result.append((omega, zeta))
    return result
