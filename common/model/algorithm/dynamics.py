"""Rigid-body dynamics of an arm through pinocchio, built once per arm, copying nothing per call.

Pinocchio style: an immutable model with its work buffer, built once per arm, and free
functions over it::

    dyn = arm_dynamics(robot)                 # once per arm (and thread)
    tau = gravity_torque(dyn, q, payload_kg=0.5)

:class:`ArmDynamics` holds the robot's model with gravity set (the robot's own model, not a
copy, when gravity is the default ``(0, 0, -9.81)``: the base mounted upright) and one
``pin.Data`` that every call reuses, so a call costs the pinocchio algorithm plus a few
hundred nanoseconds (bench/bench_dynamics.py). A payload in kg is a point mass at the tool frame;
each payload value gets its own model, built once and kept (the last
:data:`PAYLOAD_MODELS_KEPT` values), so no call copies a model after the first.
:func:`mass_matrix` (CRBA), :func:`rnea` (inverse dynamics), :func:`gravity_torque`,
:func:`center_of_mass` (and :func:`common.model.algorithm.margins.torque_margins`) also accept a
:class:`~common.model.robot.Robot`: its :class:`ArmDynamics` is then built on first use and
cached for the robot's lifetime, one per thread (a ``pin.Data`` must not be shared between
threads). The robot's model is never changed.

The static torque margins built on these are in :mod:`common.model.algorithm.margins`.
"""

from __future__ import annotations

import math
import threading
import weakref
from collections import OrderedDict
from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike, NDArray

from common.model.kinematics import KinematicModel
from common.model.robot import Robot

__all__ = [
    "GRAVITY_M_S2",
    "PAYLOAD_MODELS_KEPT",
    "ArmDynamics",
    "arm_dynamics",
    "batch_joint_placements",
    "center_of_mass",
    "dynamic_model",
    "dynamics_of",
    "gravity_torque",
    "mass_matrix",
    "rnea",
]

GRAVITY_M_S2 = (0.0, 0.0, -9.81)
PAYLOAD_MODELS_KEPT = 16
_Array = NDArray[np.float64]
_Gravity = tuple[float, float, float]
_F64 = np.dtype(np.float64)
#: pinocchio's Python calls return a new array that owns its values (eigenpy converts the
#: result), not a view of ``data``: a later call does not change an earlier result, so no
#: copy is made here (a copy was 0.4-0.5 µs, a third of a gravity call).
#: ``tests/model/test_dynamics.py`` holds pinocchio to that.
_FRESH = ("computeGeneralizedGravity", "rnea", "crba")
# Bound once: two module attribute reads less per gravity_torque call (about 5 % of a 3-DoF
# arm's call).
_NDARRAY = np.ndarray
_GENERALIZED_GRAVITY = pin.computeGeneralizedGravity


def _check_payload(payload_kg: float) -> None:
    if not (0.0 <= payload_kg < math.inf):  # also refuses NaN
        raise ValueError(f"payload {payload_kg!r} kg: expected a finite mass >= 0")


def _gravity(gravity_m_s2: ArrayLike) -> _Gravity:
    g = np.asarray(gravity_m_s2, dtype=float).reshape(-1)
    if g.shape != (3,) or not np.isfinite(g).all():
        raise ValueError(f"gravity {gravity_m_s2!r} m/s^2: expected 3 finite numbers (base frame)")
    return (float(g[0]), float(g[1]), float(g[2]))


def _loaded(
    model: pin.Model, tool_frame_id: int, payload_kg: float, gravity: _Gravity
) -> tuple[pin.Model, pin.Data]:
    _check_payload(payload_kg)
    out = pin.Model(model)
    out.gravity = pin.Motion(np.array(gravity), np.zeros(3))
    if payload_kg > 0:
        tool = out.frames[tool_frame_id]
        point = pin.Inertia(payload_kg, tool.placement.translation, np.zeros((3, 3)))
        out.inertias[tool.parentJoint] = out.inertias[tool.parentJoint] + point
    return out, out.createData()


def dynamic_model(
    robot: Robot, payload_kg: float = 0.0, gravity_m_s2: ArrayLike = GRAVITY_M_S2
) -> tuple[pin.Model, pin.Data]:
    """A copy of the model with ``payload_kg`` as a point mass at the tool, and gravity set.

    This copies: for repeated calls use :func:`arm_dynamics`, which copies once per payload."""
    return _loaded(robot.model, robot.tool_frame_id, payload_kg, _gravity(gravity_m_s2))


@dataclass(frozen=True, eq=False)
class ArmDynamics:
    """One arm's dynamics, built once by :func:`arm_dynamics`; do not mutate ``model``.

    ``model`` has ``gravity_m_s2`` (base frame, m/s^2) set; ``data`` is its work buffer,
    reused by every call (one :class:`ArmDynamics` per thread, as for any ``pin.Data``).
    It holds no reference to the :class:`~common.model.robot.Robot`, so a cache of it does
    not keep the robot alive.
    """

    model: pin.Model
    data: pin.Data
    gravity_m_s2: _Gravity
    nq: int
    tool_frame_id: int
    kinematics: KinematicModel
    shape_q: tuple[int] = field(init=False, repr=False)
    lower_triangle: tuple[_Array, _Array] = field(init=False, repr=False)
    _payloads: OrderedDict[float, tuple[pin.Model, pin.Data]] = field(
        default_factory=OrderedDict, repr=False
    )

    def __post_init__(self) -> None:
        object.__setattr__(self, "shape_q", (self.nq,))
        object.__setattr__(self, "lower_triangle", np.tril_indices(self.nq, -1))

    def with_payload(self, payload_kg: float) -> tuple[pin.Model, pin.Data]:
        """Model and data with ``payload_kg`` at the tool: built on first use, then kept."""
        if payload_kg == 0.0:
            return self.model, self.data
        pair = self._payloads.get(payload_kg)
        if pair is None:
            pair = _loaded(self.model, self.tool_frame_id, payload_kg, self.gravity_m_s2)
            self._payloads[payload_kg] = pair
            if len(self._payloads) > PAYLOAD_MODELS_KEPT:
                self._payloads.popitem(last=False)
        return pair


def arm_dynamics(robot: Robot, gravity_m_s2: ArrayLike = GRAVITY_M_S2) -> ArmDynamics:
    """Build the dynamics of ``robot`` once: its model with gravity set, and a fresh data."""
    g = _gravity(gravity_m_s2)
    own = robot.model.gravity
    if np.array_equal(own.linear, g) and not own.angular.any():
        model = robot.model  # shared, never mutated: no copy
    else:
        model, _ = _loaded(robot.model, robot.tool_frame_id, 0.0, g)
    return ArmDynamics(
        model, model.createData(), g, int(model.nq), robot.tool_frame_id, robot.kinematics
    )


# Robot -> {(thread, gravity): ArmDynamics}, dropped with the robot.
_CACHE: dict[int, dict[tuple[int, _Gravity], ArmDynamics]] = {}
# Per thread: (weak reference to the Robot gravity_torque was called with last, the model
# and data of its upright ArmDynamics): one lookup instead of two dictionaries and a thread id.
_LAST = threading.local()


def dynamics_of(arm: ArmDynamics | Robot, gravity_m_s2: ArrayLike | None = None) -> ArmDynamics:
    """``arm`` itself, or the cached :class:`ArmDynamics` of a robot (this thread's; gravity
    None: the arm's own, or upright)."""
    if isinstance(arm, ArmDynamics):
        if gravity_m_s2 is None or _gravity(gravity_m_s2) == arm.gravity_m_s2:
            return arm
        raise ValueError(
            f"gravity {gravity_m_s2!r} m/s^2: this ArmDynamics was built for "
            f"{arm.gravity_m_s2}; build one with arm_dynamics(robot, gravity_m_s2)"
        )
    if not isinstance(arm, Robot):
        raise TypeError(f"{arm!r}: expected an ArmDynamics or a Robot")
    robot = arm
    g = GRAVITY_M_S2 if gravity_m_s2 is None else _gravity(gravity_m_s2)
    per_robot = _CACHE.get(id(robot))
    if per_robot is None:
        per_robot = _CACHE[id(robot)] = {}
        weakref.finalize(robot, _CACHE.pop, id(robot), None)
    key = (threading.get_ident(), g)
    dyn = per_robot.get(key)
    if dyn is None:
        dyn = per_robot[key] = arm_dynamics(robot, g)
    return dyn


def _vector(dyn: ArmDynamics, x: ArrayLike, name: str = "q") -> _Array:
    if type(x) is np.ndarray and x.dtype is _F64 and x.shape == dyn.shape_q:
        return x  # the common case, checked in a few attribute reads
    arr = np.asarray(x, dtype=float)
    if arr.shape != dyn.shape_q:
        arr = arr.reshape(-1)
        if arr.shape != (dyn.nq,):
            raise ValueError(f"{name} has {arr.size} values: expected {dyn.nq} (one per joint)")
    return arr


def mass_matrix(arm: ArmDynamics | Robot, q: ArrayLike, payload_kg: float = 0.0) -> _Array:
    """Joint-space inertia matrix M(q), symmetric (n, n), kg m^2."""
    dyn = dynamics_of(arm, None)
    model, data = dyn.with_payload(payload_kg)
    m = pin.crba(model, data, _vector(dyn, q))  # a fresh array: see _FRESH
    lower = dyn.lower_triangle
    m[lower] = m.T[lower]  # CRBA fills the upper triangle only
    return m


def rnea(
    arm: ArmDynamics | Robot,
    q: ArrayLike,
    v: ArrayLike,
    a: ArrayLike,
    payload_kg: float = 0.0,
    gravity_m_s2: ArrayLike | None = None,
) -> _Array:
    """Inverse dynamics: tau = M(q) a + C(q, v) v + g(q), N m.

    ``gravity_m_s2`` None: the arm's own (an :class:`ArmDynamics`'s, or upright)."""
    dyn = dynamics_of(arm, gravity_m_s2)
    model, data = dyn.with_payload(payload_kg)
    qa, va, aa = _vector(dyn, q), _vector(dyn, v, "v"), _vector(dyn, a, "a")
    return pin.rnea(model, data, qa, va, aa)  # a fresh array: see _FRESH


def gravity_torque(
    arm: ArmDynamics | Robot,
    q: ArrayLike,
    payload_kg: float = 0.0,
    gravity_m_s2: ArrayLike | None = None,
) -> _Array:
    """Holding torque g(q) per joint, N m (what the actuators must supply at rest)."""
    # The hot paths (a built ArmDynamics, or the Robot this thread asked for last; no gravity
    # override, no payload; a float64 q) are inlined, and the Robot's model and data are
    # kept beside its weak reference: a call here is meant to cost the pinocchio algorithm
    # plus a few hundred nanoseconds, with what build_robot gave as with an ArmDynamics
    # (issue 23: each attribute read or call saved is 2-5 % of a 3-DoF arm's 0.45 us).
    if gravity_m_s2 is None and payload_kg == 0.0 and type(q) is _NDARRAY:
        if type(arm) is ArmDynamics:
            model, data = arm.model, arm.data
        else:
            last = _LAST.__dict__.get("robot")
            if last is None or last[0]() is not arm:
                dyn = dynamics_of(arm, None)  # also refuses what is not a Robot
                last = _LAST.robot = (weakref.ref(arm), dyn.model, dyn.data)
            model, data = last[1], last[2]
        try:  # pinocchio checks the size itself; a bad q takes the checked path below
            return _GENERALIZED_GRAVITY(model, data, q)  # fresh: see _FRESH
        except (TypeError, ValueError, RuntimeError):
            pass
    dyn = dynamics_of(arm, gravity_m_s2)
    model, data = dyn.with_payload(payload_kg)
    return pin.computeGeneralizedGravity(model, data, _vector(dyn, q))


def center_of_mass(
    arm: ArmDynamics | Robot, q: ArrayLike, payload_kg: float = 0.0
) -> tuple[float, _Array]:
    """Total mass (kg) and centre of mass (m, base frame) at q, base-fixed parts included.

    (``pin.centerOfMass`` leaves out the universe body, which here carries unit 1's twist
    unit, input casing and actuator.)
    """
    dyn = dynamics_of(arm, None)
    model, data = dyn.with_payload(payload_kg)
    pin.forwardKinematics(model, data, _vector(dyn, q))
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
