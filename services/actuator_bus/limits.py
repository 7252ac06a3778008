"""The arm the bus drives, and its limits, from what the bus itself reads on its CAN bus.

A model (``discovery/sequence``, ``model/info``) only *claims* an arm. At bring-up the bus
reads every node's identity (0x1018) and module descriptor (0x2000) over its own SDO channel
(:meth:`~services.actuator_bus.drives.DriveBus.read_chain`), and :func:`verified_model`

- refuses the model when its sequence is not that chain (:class:`ChainMismatch`, naming the
  node and what differs), and
- derives each joint's limits from the drive's identity: product code -> the catalogue's
  actuator -> position (±``position_limit_deg``), velocity (rated speed), acceleration and
  jerk (the rules of :mod:`common.model.limits`) and torque (peak). ``model/info`` may narrow
  them, never widen them.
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
    "TWIST_TOLERANCE_DEG",
    "BusModel",
    "ChainMismatch",
    "DetectedDrive",
    "JointLimits",
    "bus_model",
    "hardware_limits",
    "verified_model",
]

#: a descriptor's twist (centi-degrees on the wire) matches the sequence's within this
TWIST_TOLERANCE_DEG = 0.01


class ChainMismatch(MoirsError):
    """The model's sequence is not the chain on the bus; the message names the node."""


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


def _claimed(given: Mapping[str, Any], hw: JointLimits) -> JointLimits:
    """``hw`` narrowed by a model/info limits entry (a wider or malformed value is ignored)."""

    def value(key: str, default: float) -> float:
        raw = given.get(key)
        if isinstance(raw, int | float) and not isinstance(raw, bool) and math.isfinite(raw):
            return float(raw)
        return default

    return JointLimits(
        lower_rad=max(hw.lower_rad, value("lower", hw.lower_rad)),
        upper_rad=min(hw.upper_rad, value("upper", hw.upper_rad)),
        velocity_rad_s=min(hw.velocity_rad_s, abs(value("velocity", hw.velocity_rad_s))),
        effort_nm=min(hw.effort_nm, abs(value("effort", hw.effort_nm))),
        acceleration_rad_s2=min(
            hw.acceleration_rad_s2, abs(value("acceleration", hw.acceleration_rad_s2))
        ),
        jerk_rad_s3=min(hw.jerk_rad_s3, abs(value("jerk", hw.jerk_rad_s3))),
    )


def bus_model(
    model_id: str,
    sequence: str | UnitSequence,
    info: ModelInfo | None = None,
    catalogue: Catalogue | None = None,
) -> BusModel:
    """The model a message claims: the catalogue's limits of its kinds, narrowed by ``info``."""
    seq = parse_sequence(sequence) if isinstance(sequence, str) else sequence
    cat = catalogue or default_catalogue()
    n = len(seq.units)
    names = (
        tuple(info.joint_names) if info is not None else tuple(f"joint_{i + 1}" for i in range(n))
    )
    if len(names) != n:
        raise MoirsError(f"model {model_id}: {len(names)} joint names for {n} modules")
    limits = []
    for i, unit in enumerate(seq.units):
        if unit.kind not in cat.actuators:
            raise MoirsError(f"model {model_id}: unit {i + 1} has unknown kind {unit.kind!r}")
        hw = hardware_limits(cat.actuators[unit.kind])
        given = info.limits[i] if info is not None and info.limits and i < len(info.limits) else {}
        limits.append(_claimed(dict(given) if isinstance(given, Mapping) else {}, hw))
    return BusModel(
        model_id,
        format_sequence(seq),
        names,
        tuple(range(1, n + 1)),
        tuple(u.kind for u in seq.units),
        tuple(limits),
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
    limits = []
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
        limits.append(
            _claimed(
                {
                    "lower": lim.lower_rad,
                    "upper": lim.upper_rad,
                    "velocity": lim.velocity_rad_s,
                    "effort": lim.effort_nm,
                    "acceleration": lim.acceleration_rad_s2,
                    "jerk": lim.jerk_rad_s3,
                },
                hw,
            )
        )
    if extra_node is not None:
        raise ChainMismatch(
            f"{where}: node {extra_node} answers too, the model has only {model.dof} modules"
        )
    return dataclasses.replace(model, limits=tuple(limits), verified=True)
