"""Modular kinematics, paper eqs. 3-10, with design.md's mapping of the twists.

Each unit i maps its input frame to its output frame::

    A_i(q_i) = Trans(x01, 0, z01) RotY(pivot)      eq. 4   input  -> pivot frame
             · Trans(0, 0, z12)   RotZ(q_i)        eq. 5   pivot  -> joint frame
             · Trans(x23, 0, 0)   RotX(port)       eq. 6   joint  -> output (units 3, 4)

and the chain is their product, eq. 3. The base frame is unit 1's input frame;
the tool frame is the last unit's output frame.

As in pinocchio, the :class:`KinematicModel` is immutable and the algorithms are
free functions over it. This module is the readable reference; the fast path is
pinocchio on the generated URDF (:mod:`common.model.robot`), and the tests hold the two
equal to 1e-9. Placements are 4x4 homogeneous matrices, lengths in metres,
angles in radians.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from common.fabric.exceptions import SequenceError
from common.model.catalogue import Actuator, Catalogue, UnitType, default_catalogue
from common.model.sequence import Sequence, Unit

__all__ = [
    "AxisRelation",
    "KinematicModel",
    "UnitKinematics",
    "axis_relation",
    "build_model",
    "joint_axes",
    "joint_names",
    "joint_placements",
    "rot_x",
    "rot_y",
    "rot_z",
    "tool_placement",
    "translation",
    "unit_transform",
]

Matrix = NDArray[np.float64]


def translation(x: float, y: float, z: float) -> Matrix:
    m = np.eye(4)
    m[:3, 3] = (x, y, z)
    return m


def _rot(axis: int, angle_rad: float) -> Matrix:
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    m = np.eye(4)
    m[i, i], m[i, j], m[j, i], m[j, j] = c, -s, s, c
    return m


def rot_x(angle_rad: float) -> Matrix:
    return _rot(0, angle_rad)


def rot_y(angle_rad: float) -> Matrix:
    return _rot(1, angle_rad)


def rot_z(angle_rad: float) -> Matrix:
    return _rot(2, angle_rad)


def _frozen(m: Matrix) -> Matrix:
    m.setflags(write=False)
    return m


@dataclass(frozen=True, slots=True)
class UnitKinematics:
    """The constant parts of one unit's transform (eqs. 4 and 6) and its z12 (eq. 5)."""

    unit: Unit
    actuator: Actuator
    unit_type: UnitType
    input_M_pivot: Matrix  # eq. 4
    z12_m: float
    joint_M_output: Matrix  # eq. 6 (identity for units without a link)


@dataclass(frozen=True, slots=True)
class KinematicModel:
    """An immutable kinematic model of one sequence."""

    sequence: Sequence
    units: tuple[UnitKinematics, ...]
    joint_names: tuple[str, ...]
    lower_rad: Matrix
    upper_rad: Matrix
    velocity_limit_rad_s: Matrix
    effort_limit_nm: Matrix

    @property
    def nq(self) -> int:
        return len(self.units)


def joint_names(dof: int) -> tuple[str, ...]:
    """Joint ``i`` is the actuator at address ``i`` (paper section 4.4)."""
    return tuple(f"joint_{i}" for i in range(1, dof + 1))


def build_model(sequence: Sequence, catalogue: Catalogue | None = None) -> KinematicModel:
    cat = catalogue or default_catalogue()
    if not sequence.units:
        raise SequenceError("empty sequence: expected at least one unit")
    units = []
    for i, unit in enumerate(sequence.units, start=1):
        if unit.kind not in cat.actuators:
            raise SequenceError(f"unit kind {unit.kind!r} of module {i} is not in the catalogue")
        if unit.k not in cat.unit_types:
            raise SequenceError(f"unit type {unit.k} of module {i} is not in the catalogue")
        ut = cat.unit_types[unit.k]
        input_M_pivot = translation(ut.x01_m, 0.0, ut.z01_m) @ rot_y(math.radians(unit.pivot_deg))
        joint_M_output = translation(ut.x23_m, 0.0, 0.0) @ rot_x(math.radians(unit.port_deg))
        units.append(
            UnitKinematics(
                unit=unit,
                actuator=cat.actuators[unit.kind],
                unit_type=ut,
                input_M_pivot=_frozen(input_M_pivot),
                z12_m=ut.z12_m,
                joint_M_output=_frozen(joint_M_output),
            )
        )
    limits = np.array([u.actuator.position_limit_rad for u in units])
    return KinematicModel(
        sequence=sequence,
        units=tuple(units),
        joint_names=joint_names(len(units)),
        lower_rad=_frozen(-limits),
        upper_rad=_frozen(limits.copy()),
        velocity_limit_rad_s=_frozen(np.array([u.actuator.velocity_limit_rad_s for u in units])),
        effort_limit_nm=_frozen(np.array([u.actuator.peak_torque_nm for u in units])),
    )


def _check_q(model: KinematicModel, q: ArrayLike) -> Matrix:
    q_arr = np.asarray(q, dtype=float).reshape(-1)
    if q_arr.shape != (model.nq,):
        raise ValueError(f"q has {q_arr.size} values: expected {model.nq} (one per joint)")
    return q_arr


def unit_transform(unit: UnitKinematics, q_rad: float) -> Matrix:
    """A^k of eqs. 7-10: the unit's input frame to its output frame at joint angle q."""
    return (
        unit.input_M_pivot @ translation(0.0, 0.0, unit.z12_m) @ rot_z(q_rad) @ unit.joint_M_output
    )


def joint_placements(model: KinematicModel, q: ArrayLike) -> Matrix:
    """``oMj``: every joint frame (after its rotation) in the base frame, shape (n, 4, 4)."""
    q_arr = _check_q(model, q)
    out = np.empty((model.nq, 4, 4))
    o_M_in = np.eye(4)
    for i, unit in enumerate(model.units):
        o_M_j = o_M_in @ unit.input_M_pivot @ translation(0.0, 0.0, unit.z12_m) @ rot_z(q_arr[i])
        out[i] = o_M_j
        o_M_in = o_M_j @ unit.joint_M_output
    return out


def tool_placement(model: KinematicModel, q: ArrayLike) -> Matrix:
    """``oMtool``: the last unit's output frame in the base frame."""
    o_M_j = joint_placements(model, q)[-1]
    return np.asarray(o_M_j @ model.units[-1].joint_M_output)


def joint_axes(model: KinematicModel, q: ArrayLike) -> tuple[Matrix, Matrix]:
    """Joint axes in the base frame: (points on each axis, unit directions), each (n, 3)."""
    placements = joint_placements(model, q)
    return placements[:, :3, 3].copy(), placements[:, :3, 2].copy()


@dataclass(frozen=True, slots=True)
class AxisRelation:
    """How two joint axes sit: ``kind`` is coincident, parallel, intersecting or skew.

    ``angle_deg`` is the angle from the first direction to the second (0-180);
    ``distance_m`` the length of their common normal.
    """

    kind: str
    angle_deg: float
    distance_m: float


def axis_relation(
    p1: ArrayLike, d1: ArrayLike, p2: ArrayLike, d2: ArrayLike, tol: float = 1e-9
) -> AxisRelation:
    a1, u1 = np.asarray(p1, float), np.asarray(d1, float)
    a2, u2 = np.asarray(p2, float), np.asarray(d2, float)
    u1, u2 = u1 / np.linalg.norm(u1), u2 / np.linalg.norm(u2)
    angle = math.degrees(math.atan2(np.linalg.norm(np.cross(u1, u2)), float(u1 @ u2)))
    cross = np.cross(u1, u2)
    w = a2 - a1
    if np.linalg.norm(cross) < tol:
        distance = float(np.linalg.norm(w - (w @ u1) * u1))
        return AxisRelation("coincident" if distance < tol else "parallel", angle, distance)
    distance = abs(float(w @ cross)) / float(np.linalg.norm(cross))
    return AxisRelation("intersecting" if distance < tol else "skew", angle, distance)
