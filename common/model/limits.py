"""The limits and controller file of an arm, in YAML (``moirs-limits/1``).

Per joint: the node id (the joint number, as the paper's actuator address), position,
velocity, acceleration and jerk limits, nominal and peak torque, and the PID gains.

Defaults, where the paper gives no number:

* position: +-``position_limit_deg`` of the catalogue (170 degrees: the flex cable);
* velocity: the rated speed of Table 1 (rpm -> rad/s);
* acceleration: velocity / ``ACCELERATION_TIME_S`` (0.5 s from rest to full speed);
* jerk: acceleration / ``JERK_TIME_S`` (0.05 s to build up full acceleration);
* PID: the catalogue's gains, the paper's [2, 0, 0.05] (section 4.4).

``limits_from_yaml(limits_to_yaml(x)) == x``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import yaml

from common.fabric.exceptions import MoirsError
from common.model.kinematics import KinematicModel
from common.model.sequence import format_sequence, model_id

__all__ = [
    "ACCELERATION_TIME_S",
    "JERK_TIME_S",
    "SCHEMA",
    "ArmLimits",
    "JointLimits",
    "LimitsError",
    "arm_limits",
    "limits_from_yaml",
    "limits_to_yaml",
]

SCHEMA = "moirs-limits/1"
ACCELERATION_TIME_S = 0.5
JERK_TIME_S = 0.05


class LimitsError(MoirsError, ValueError):
    """A limits file is malformed."""


@dataclass(frozen=True, slots=True)
class JointLimits:
    name: str
    node_id: int
    kind: str
    lower_rad: float
    upper_rad: float
    velocity_rad_s: float
    acceleration_rad_s2: float
    jerk_rad_s3: float
    nominal_torque_nm: float
    peak_torque_nm: float
    pid: tuple[float, float, float]


@dataclass(frozen=True, slots=True)
class ArmLimits:
    sequence: str
    model_id: str
    joints: tuple[JointLimits, ...]
    acceleration_time_s: float = ACCELERATION_TIME_S
    jerk_time_s: float = JERK_TIME_S


def arm_limits(
    kinematics: KinematicModel,
    *,
    acceleration_time_s: float = ACCELERATION_TIME_S,
    jerk_time_s: float = JERK_TIME_S,
) -> ArmLimits:
    """Limits of every joint from the catalogue, with the documented defaults."""
    for name, value in (("acceleration_time_s", acceleration_time_s), ("jerk_time_s", jerk_time_s)):
        if not math.isfinite(value) or value <= 0:
            raise LimitsError(f"{name}={value!r}: expected a positive number of seconds")
    joints = []
    for i, unit in enumerate(kinematics.units):
        act = unit.actuator
        v = act.velocity_limit_rad_s
        a = v / acceleration_time_s
        joints.append(
            JointLimits(
                name=kinematics.joint_names[i],
                node_id=i + 1,
                kind=unit.unit.kind,
                lower_rad=float(kinematics.lower_rad[i]),
                upper_rad=float(kinematics.upper_rad[i]),
                velocity_rad_s=v,
                acceleration_rad_s2=a,
                jerk_rad_s3=a / jerk_time_s,
                nominal_torque_nm=act.nominal_torque_nm,
                peak_torque_nm=act.peak_torque_nm,
                pid=act.pid,
            )
        )
    seq = kinematics.sequence
    return ArmLimits(
        format_sequence(seq), model_id(seq), tuple(joints), acceleration_time_s, jerk_time_s
    )


def limits_to_yaml(limits: ArmLimits) -> str:
    doc = {
        "schema": SCHEMA,
        "sequence": limits.sequence,
        "model_id": limits.model_id,
        "defaults": {
            "acceleration_time_s": limits.acceleration_time_s,
            "jerk_time_s": limits.jerk_time_s,
        },
        "controller": {
            "type": "decentralized_position_pid",
            "joints": [j.name for j in limits.joints],
        },
        "joints": [
            {
                "name": j.name,
                "node_id": j.node_id,
                "kind": j.kind,
                "position_rad": {"lower": j.lower_rad, "upper": j.upper_rad},
                "velocity_rad_s": j.velocity_rad_s,
                "acceleration_rad_s2": j.acceleration_rad_s2,
                "jerk_rad_s3": j.jerk_rad_s3,
                "torque_nm": {"nominal": j.nominal_torque_nm, "peak": j.peak_torque_nm},
                "pid": {"p": j.pid[0], "i": j.pid[1], "d": j.pid[2]},
            }
            for j in limits.joints
        ],
    }
    header = "# moirs limits and controller file; units in the key names (rad, s, N m)\n"
    # The C emitter when PyYAML has it: 10x faster, same text.
    dumper = getattr(yaml, "CSafeDumper", yaml.SafeDumper)
    return header + yaml.dump(doc, Dumper=dumper, sort_keys=False)


def _get(mapping: Any, key: str, where: str) -> Any:
    if not isinstance(mapping, dict) or key not in mapping:
        raise LimitsError(f"{where}: missing {key!r}")
    return mapping[key]


def _num(value: Any, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise LimitsError(f"{where} = {value!r}: expected a finite number")
    return float(value)


def limits_from_yaml(text: str) -> ArmLimits:
    """Parse a limits file; raises :class:`LimitsError` naming the bad entry."""
    try:
        doc = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise LimitsError(f"limits file is not valid YAML: {exc}") from exc
    if _get(doc, "schema", "limits file") != SCHEMA:
        raise LimitsError(f"limits file schema {doc.get('schema')!r}: expected {SCHEMA!r}")
    defaults = _get(doc, "defaults", "limits file")
    joints = []
    for i, raw in enumerate(_get(doc, "joints", "limits file") or []):
        w = f"joints[{i}]"
        pos = _get(raw, "position_rad", w)
        torque = _get(raw, "torque_nm", w)
        pid = _get(raw, "pid", w)
        node_id = _get(raw, "node_id", w)
        if isinstance(node_id, bool) or not isinstance(node_id, int) or node_id < 1:
            raise LimitsError(f"{w}.node_id = {node_id!r}: expected a positive integer")
        joints.append(
            JointLimits(
                name=str(_get(raw, "name", w)),
                node_id=node_id,
                kind=str(_get(raw, "kind", w)),
                lower_rad=_num(_get(pos, "lower", f"{w}.position_rad"), f"{w}.position_rad.lower"),
                upper_rad=_num(_get(pos, "upper", f"{w}.position_rad"), f"{w}.position_rad.upper"),
                velocity_rad_s=_num(_get(raw, "velocity_rad_s", w), f"{w}.velocity_rad_s"),
                acceleration_rad_s2=_num(
                    _get(raw, "acceleration_rad_s2", w), f"{w}.acceleration_rad_s2"
                ),
                jerk_rad_s3=_num(_get(raw, "jerk_rad_s3", w), f"{w}.jerk_rad_s3"),
                nominal_torque_nm=_num(
                    _get(torque, "nominal", f"{w}.torque_nm"), f"{w}.torque_nm.nominal"
                ),
                peak_torque_nm=_num(_get(torque, "peak", f"{w}.torque_nm"), f"{w}.torque_nm.peak"),
                pid=tuple(_num(_get(pid, k, f"{w}.pid"), f"{w}.pid.{k}") for k in "pid"),  # type: ignore[arg-type]
            )
        )
    return ArmLimits(
        sequence=str(_get(doc, "sequence", "limits file")),
        model_id=str(_get(doc, "model_id", "limits file")),
        joints=tuple(joints),
        acceleration_time_s=_num(
            _get(defaults, "acceleration_time_s", "defaults"), "defaults.acceleration_time_s"
        ),
        jerk_time_s=_num(_get(defaults, "jerk_time_s", "defaults"), "defaults.jerk_time_s"),
    )
