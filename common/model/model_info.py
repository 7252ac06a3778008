"""The model info: the payload of ``moirs/{robot}/model/info`` and of ``moirs info --json``.

It carries the core fields of :class:`common.fabric.messages.ModelInfo` (``model_id``, ``dof``,
``joint_names``, ``sequence``, ``limits``, ``masses``, ``static_torque_margins``) and
extends them; the full shape is ``common/fabric/schemas/model_info_full.json`` (docs/model.md).
``masses`` are per unit in chain order (kg, every part of the unit, link included).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from common.model.algorithm.clearance import PowerUp
from common.model.algorithm.dynamics import batch_joint_placements
from common.model.algorithm.margins import TorqueMargins
from common.model.assembly import grid_warnings, rule_violations
from common.model.catalogue import Catalogue, default_catalogue
from common.model.dh import DHTable
from common.model.limits import ArmLimits
from common.model.robot import Robot
from common.model.sequence import format_sequence
from common.model.srdf import CollisionMatrix, sample_configurations

__all__ = ["REACH_SAMPLES", "info_dict", "reach_m", "unit_masses_kg"]

REACH_SAMPLES = 1024


def unit_masses_kg(robot: Robot, catalogue: Catalogue | None = None) -> list[float]:
    cat = catalogue or default_catalogue()
    out = []
    for unit in robot.sequence.units:
        act = cat.actuators[unit.kind]
        parts = list(act.part_names)
        link = cat.unit_types[unit.k].link
        if link is not None:
            parts.append(link)
        out.append(sum(cat.part(p).mass_kg for p in parts))
    return out


def reach_m(robot: Robot, samples: int = REACH_SAMPLES, seed: int = 0) -> float:
    """Largest distance (m) from joint 1's origin to the tool over q = 0 and seeded samples."""
    q = sample_configurations(robot.model, samples, seed)
    q[0] = 0.0
    rot, pos = batch_joint_placements(robot.model, q)
    tool = robot.model.frames[robot.tool_frame_id]
    j = tool.parentJoint
    tip = np.einsum("nab,b->na", rot[:, j], tool.placement.translation) + pos[:, j]
    return float(np.linalg.norm(tip - pos[:, 1], axis=1).max())


def _finite(x: float) -> float | None:
    return x if math.isfinite(x) else None


def info_dict(
    robot: Robot,
    limits: ArmLimits,
    margins: TorqueMargins,
    matrix: CollisionMatrix,
    dh: DHTable,
    catalogue: Catalogue | None = None,
    power_up: PowerUp | None = None,
) -> dict[str, Any]:
    """Everything a planner, a controller or a person asks about the arm, JSON-ready.

    ``power_up`` (q = 0's self-clearance and the rest pose) fills ``clearance``; without it
    the field is left out (the schema does not require it) and the home-pose collisions of
    the SRDF's sampling are the only word on self-collision."""
    cat = catalogue or default_catalogue()
    seq = robot.sequence
    masses = unit_masses_kg(robot, cat)
    violations = [v.message for v in rule_violations(seq, cat)]
    warnings = [str(w) for w in grid_warnings(seq, cat)] + violations
    for j in margins.joints:
        if j.worst_torque_nm > j.peak_nm:
            warnings.append(
                f"{j.joint}: worst holding torque {j.worst_torque_nm:.2f} N m exceeds the peak "
                f"{j.peak_nm:g} N m ({j.kind})"
            )
        elif j.worst_torque_nm > j.nominal_nm:
            warnings.append(
                f"{j.joint}: worst holding torque {j.worst_torque_nm:.2f} N m exceeds the nominal "
                f"{j.nominal_nm:g} N m ({j.kind}); it holds only below peak, not continuously"
            )
    warnings += [f"epsilon rule and torque check disagree: {d}" for d in margins.disagreements]
    if power_up is None:
        warnings += [
            f"links {a} and {b} are in collision at the home pose (q = 0)"
            for a, b in matrix.home_collisions
        ]
    elif power_up.zero.state != "clear":
        warnings.append(power_up.message())
    max_payload = margins.max_payload_kg
    extra = {} if power_up is None else {"clearance": power_up.to_dict()}
    return extra | {
        "model_id": robot.model_id,
        "sequence": format_sequence(seq),
        "dof": seq.dof,
        "joint_names": list(robot.kinematics.joint_names),
        "total_mass_kg": sum(masses),
        "masses": masses,
        "reach_m": reach_m(robot),
        "limits": [
            {
                "name": j.name,
                "node_id": j.node_id,
                "kind": j.kind,
                "lower": j.lower_rad,
                "upper": j.upper_rad,
                "velocity": j.velocity_rad_s,
                "acceleration": j.acceleration_rad_s2,
                "jerk": j.jerk_rad_s3,
                "effort": j.peak_torque_nm,
                "nominal_torque": j.nominal_torque_nm,
                "pid": list(j.pid),
            }
            for j in limits.joints
        ],
        "dh": [
            {"a": r.a_m, "alpha": r.alpha_rad, "d": r.d_m, "theta": r.theta_rad} for r in dh.rows
        ],
        "payload_kg": margins.payload_kg,
        # None: over nominal with no payload at all, or (unbounded) gravity never loads a joint.
        "max_payload_kg": None if max_payload is None else _finite(max_payload),
        "max_payload_unbounded": max_payload is not None and not math.isfinite(max_payload),
        "static_torque_margins": [
            {
                "joint": j.joint,
                "kind": j.kind,
                "worst_torque_nm": j.worst_torque_nm,
                "worst_q_rad": list(j.worst_q_rad),
                "nominal_nm": j.nominal_nm,
                "peak_nm": j.peak_nm,
                "margin_nominal": j.margin_nominal,
                "margin_peak": j.margin_peak,
                "torque_ok": j.torque_ok,
                "epsilon": j.epsilon,
                "same_kind_from_here": j.same_kind_from_here,
                "epsilon_ok": j.epsilon_ok,
            }
            for j in margins.joints
        ],
        "torque_check": {
            "ok_nominal": margins.ok_nominal,
            "ok_peak": margins.ok_peak,
            "poses": margins.poses,
        },
        "epsilon_rule": {"ok": not violations, "violations": violations},
        "disagreements": list(margins.disagreements),
        "collision": {
            "samples": matrix.samples,
            "seed": matrix.seed,
            "padding_m": matrix.padding_m,
            "disabled": matrix.reasons(),
            "enabled": len(matrix.enabled),
        },
        "warnings": warnings,
    }
