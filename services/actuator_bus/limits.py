"""The arm the bus drives, and its limits, from what the bus itself reads on its CAN bus.

A model (``discovery/sequence``, ``model/info``) only *claims* an arm. At bring-up the bus
reads every node's identity (0x1018) and module descriptor (0x2000) over its own SDO channel
(:meth:`~services.actuator_bus.drives.DriveBus.read_chain`), and :func:`verified_model`

- refuses the model when its sequence is not that chain (:class:`ChainMismatch`, naming the
  node and what differs), and
- derives each joint's limits from the drive's identity: product code -> the catalogue's
  actuator -> position (±``position_limit_deg``), velocity (rated speed), acceleration and
  jerk (the rules of :mod:`common.model.limits`) and torque (peak). ``model/info`` may narrow
  them, never widen them, and never below :data:`LIMIT_FLOOR` of the hardware's: a value that
  is zero, negative, not finite or under that floor refuses the whole message
  (:class:`LimitsRefused`). ``BusModel.hardware`` keeps the unnarrowed limits: the stop uses
  them, never a number from the wire.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from common.canbus.objects import ModuleDescriptor, ModuleIdentity
from common.fabric.exceptions import MoirsError
from common.fabric.messages import ModelInfo
from common.model.catalogue import Actuator, Catalogue, default_catalogue
from common.model.limits import ACCELERATION_TIME_S, JERK_TIME_S
from common.model.sequence import Sequence as UnitSequence
from common.model.sequence import Unit, format_sequence, format_unit, parse_sequence

__all__ = [
    "LIMIT_FLOOR",
    "TWIST_TOLERANCE_DEG",
    "BusModel",
    "ChainMismatch",
    "DetectedDrive",
    "JointLimits",
    "LimitsRefused",
    "bus_model",
    "hardware_limits",
    "verified_model",
]

#: a descriptor's twist (centi-degrees on the wire) matches the sequence's within this
TWIST_TOLERANCE_DEG = 0.01


#: a limit from the wire may narrow the hardware's down to this fraction of it, no further:
#: below it a "limit" is a typo or an attack (a stop under 1e-3 rad/s² lasts minutes), and the
#: whole message is refused. For positions: the span upper - lower, of the hardware's span.
LIMIT_FLOOR = 0.01


class ChainMismatch(MoirsError):
    """The model's sequence is not the chain on the bus; the message names the node."""


class LimitsRefused(MoirsError):
    """A ``model/info`` limit the bus will not take (zero, negative, not finite, under the
    floor, not a number); the whole message is refused and the limits stay what they were."""


@dataclass(frozen=True, slots=True)
class JointLimits:
    """One joint's limits: position (rad), velocity (rad/s), acceleration (rad/s²), jerk
    (rad/s³), torque (N·m). Trajectories are checked against all of them."""

    lower_rad: float
    upper_rad: float
    velocity_rad_s: float
    effort_nm: float
    acceleration_rad_s2: float
    jerk_rad_s3: float


@dataclass(frozen=True, slots=True)
class DetectedDrive:
    """What the bus read from one node at bring-up."""

    node_id: int
    identity: ModuleIdentity
    descriptor: ModuleDescriptor

    @property
    def unit(self) -> Unit:
        return self.descriptor.unit


@dataclass(frozen=True, slots=True)
class BusModel:
    """The arm the bus drives: joint ``i`` is the module at position ``i + 1``, node ``i + 1``.

    ``limits`` are the model's claim until :func:`verified_model` replaces them with the
    hardware's (narrowed by the claim); ``verified`` says which.
    """

    model_id: str
    sequence: str
    joint_names: tuple[str, ...]
    node_ids: tuple[int, ...]
    kinds: tuple[str, ...]
    limits: tuple[JointLimits, ...]
    verified: bool = False
    #: the catalogue's limits of each joint's kind (of the drive's identity once verified),
    #: never narrowed by the wire: what the stop plans with
    hardware: tuple[JointLimits, ...] = ()

    @property
    def dof(self) -> int:
        return len(self.joint_names)

    def module_label(self, joint: int) -> str:
        """``module 3 (node 3, L)`` for joint index 2."""
        return f"module {joint + 1} (node {self.node_ids[joint]}, {self.kinds[joint]})"


def hardware_limits(actuator: Actuator) -> JointLimits:
    """The limits of a drive that identifies as ``actuator`` (docs/actuator-bus.md §Limits)."""
    velocity = actuator.velocity_limit_rad_s
    acceleration = velocity / ACCELERATION_TIME_S
    return JointLimits(
        lower_rad=-actuator.position_limit_rad,
        upper_rad=actuator.position_limit_rad,
        velocity_rad_s=velocity,
        effort_nm=actuator.peak_torque_nm,
        acceleration_rad_s2=acceleration,
        jerk_rad_s3=acceleration / JERK_TIME_S,
    )


_MAGNITUDES = (
    ("velocity", "velocity_rad_s", "rad/s"),
    ("acceleration", "acceleration_rad_s2", "rad/s²"),
    ("jerk", "jerk_rad_s3", "rad/s³"),
    ("effort", "effort_nm", "N·m"),
)


def _claimed(given: Mapping[str, Any], hw: JointLimits, joint: str = "") -> JointLimits:
    """``hw`` narrowed by a model/info limits entry; a wider value leaves the hardware's. Raises
    :class:`LimitsRefused` for a value that is no finite number, zero, negative, or under
    :data:`LIMIT_FLOOR` of the hardware's."""
    where = f"{joint} " if joint else ""

    def value(key: str) -> float | None:
        raw = given.get(key)
        if raw is None:
            return None
        if not isinstance(raw, int | float) or isinstance(raw, bool) or not math.isfinite(raw):
            raise LimitsRefused(f"{where}{key} limit {raw!r} is not a finite number")
        return float(raw)

    out: dict[str, float] = {}
    for key, field, unit in _MAGNITUDES:
        hw_value = getattr(hw, field)
        claim = value(key)
        if claim is None or claim >= hw_value:
            out[field] = hw_value
            continue
        floor = LIMIT_FLOOR * hw_value
        if not claim >= floor:
            raise LimitsRefused(
                f"{where}{key} limit {claim:g} {unit} is under the floor {floor:.4g} {unit} "
                f"({LIMIT_FLOOR:.0%} of the hardware's {hw_value:.4g} {unit})"
            )
        out[field] = claim
    lower, upper = value("lower"), value("upper")
    lo = hw.lower_rad if lower is None else max(hw.lower_rad, lower)
    hi = hw.upper_rad if upper is None else min(hw.upper_rad, upper)
    span_floor = LIMIT_FLOOR * (hw.upper_rad - hw.lower_rad)
    if not hi - lo >= span_floor:
        raise LimitsRefused(
            f"{where}position limits [{lo:g}, {hi:g}] rad span {hi - lo:g} rad, under the floor "
            f"{span_floor:.4g} rad ({LIMIT_FLOOR:.0%} of the hardware's span)"
        )
    return JointLimits(lower_rad=lo, upper_rad=hi, **out)


def _as_claim(lim: JointLimits) -> dict[str, float]:
    return {
        "lower": lim.lower_rad,
        "upper": lim.upper_rad,
        "velocity": lim.velocity_rad_s,
        "effort": lim.effort_nm,
        "acceleration": lim.acceleration_rad_s2,
        "jerk": lim.jerk_rad_s3,
    }


def bus_model(
    model_id: str,
    sequence: str | UnitSequence,
    info: ModelInfo | None = None,
    catalogue: Catalogue | None = None,
) -> BusModel:
    """The model a message claims: the catalogue's limits of its kinds, narrowed by ``info``;
    raises :class:`LimitsRefused` for a limit the bus will not take."""
    seq = parse_sequence(sequence) if isinstance(sequence, str) else sequence
    cat = catalogue or default_catalogue()
    n = len(seq.units)
    names = (
        tuple(info.joint_names) if info is not None else tuple(f"joint_{i + 1}" for i in range(n))
    )
    if len(names) != n:
        raise MoirsError(f"model {model_id}: {len(names)} joint names for {n} modules")
    limits, hardware = [], []
    for i, unit in enumerate(seq.units):
        if unit.kind not in cat.actuators:
            raise MoirsError(f"model {model_id}: unit {i + 1} has unknown kind {unit.kind!r}")
        hw = hardware_limits(cat.actuators[unit.kind])
        given = info.limits[i] if info is not None and info.limits and i < len(info.limits) else {}
        if not isinstance(given, Mapping):
            raise LimitsRefused(f"model {model_id}: limits of {names[i]} {given!r} are no object")
        try:
            limits.append(_claimed(given, hw, names[i]))
        except LimitsRefused as exc:
            raise LimitsRefused(f"model/info {model_id}: {exc}") from None
        hardware.append(hw)
    return BusModel(
        model_id,
        format_sequence(seq),
        names,
        tuple(range(1, n + 1)),
        tuple(u.kind for u in seq.units),
        tuple(limits),
        hardware=tuple(hardware),
    )


def _actuator_of(drive: DetectedDrive, cat: Catalogue) -> Actuator:
    code = drive.identity.product_code
    for actuator in cat.actuators.values():
        if actuator.product_code == code:
            return actuator
    known = ", ".join(f"{a.kind}=0x{a.product_code:08X}" for a in cat.actuators.values())
    raise ChainMismatch(
        f"node {drive.node_id}: product code 0x{code:08X} is no actuator of the catalogue ({known})"
    )


def _same_unit(a: Unit, b: Unit) -> bool:
    return (
        a.kind == b.kind
        and a.k == b.k
        and abs(a.pivot_deg - b.pivot_deg) <= TWIST_TOLERANCE_DEG
        and abs(a.port_deg - b.port_deg) <= TWIST_TOLERANCE_DEG
    )


def verified_model(
    model: BusModel,
    drives: list[DetectedDrive],
    extra_node: int | None,
    catalogue: Catalogue | None = None,
) -> BusModel:
    """``model`` with the limits of the drives the bus found, or raise :class:`ChainMismatch`.

    ``drives`` are what nodes ``1..dof`` answered; ``extra_node`` is a node after them that
    answered too (the chain is longer than the model), or None.
    """
    cat = catalogue or default_catalogue()
    claimed = parse_sequence(model.sequence, cat).units
    where = f"model {model.model_id} ({model.sequence}) is not the chain on the bus"
    limits, hardware = [], []
    for j, (drive, unit) in enumerate(zip(drives, claimed, strict=True)):
        actuator = _actuator_of(drive, cat)
        if actuator.kind != drive.descriptor.kind:
            raise ChainMismatch(
                f"{where}: node {drive.node_id} identifies as {actuator.kind} (product code "
                f"0x{drive.identity.product_code:08X}) but its descriptor says "
                f"{drive.descriptor.kind!r}"
            )
        if not _same_unit(drive.unit, unit):
            raise ChainMismatch(
                f"{where}: node {drive.node_id} is {format_unit(drive.unit)}, the model says "
                f"{format_unit(unit)}"
            )
        hw = hardware_limits(actuator)
        lim = model.limits[j]
        # the claimed limits were built from the catalogue too; keep the narrower of both
        limits.append(_claimed(_as_claim(lim), hw, model.joint_names[j]))
        hardware.append(hw)
    if extra_node is not None:
        raise ChainMismatch(
            f"{where}: node {extra_node} answers too, the model has only {model.dof} modules"
        )
    return dataclasses.replace(model, limits=tuple(limits), verified=True, hardware=tuple(hardware))
