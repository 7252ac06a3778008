"""Everything a planner and a controller need from one sequence, in one call.

::

    model = build_complete_model(parse_sequence("H1-H4(pivot=90)-L4"))
    model.urdf, model.srdf, model.limits_yaml, model.info

This is what the modelgen service publishes. It takes about 60 ms for a 6-DoF arm
(bench/bench_model.py); most of it is the SRDF's collision sampling. It also decides where
the arm can be at power-up (:mod:`common.model.algorithm.clearance`): q = 0, or the rest pose where
q = 0 self-intersects; an arm with no collision-free pose is refused
(:class:`~common.model.algorithm.clearance.SelfCollisionError`).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any

from common.model.algorithm.clearance import PowerUp, power_up
from common.model.algorithm.margins import TorqueMargins, torque_margins
from common.model.assembly import check_assembly
from common.model.catalogue import Catalogue, default_catalogue
from common.model.dh import DHTable
from common.model.dh_sequence import sequence_to_dh
from common.model.limits import ArmLimits, arm_limits, limits_to_yaml
from common.model.model_info import info_dict
from common.model.robot import Robot, build_robot
from common.model.sequence import Sequence
from common.model.srdf import CollisionMatrix, collision_matrix, srdf_xml

__all__ = ["CompleteModel", "build_complete_model"]


@dataclass(frozen=True)
class CompleteModel:
    """The frozen bundle: robot (pinocchio), URDF, SRDF, limits file, DH table and info."""

    robot: Robot
    urdf: str
    srdf: str
    collision_matrix: CollisionMatrix
    limits: ArmLimits
    limits_yaml: str
    dh: DHTable
    margins: TorqueMargins
    info: Mapping[str, Any]
    power_up: PowerUp

    @property
    def model_id(self) -> str:
        return self.robot.model_id


def build_complete_model(
    sequence: Sequence,
    *,
    name: str = "arm",
    catalogue: Catalogue | None = None,
    payload_kg: float = 0.0,
    samples: int = 2000,
    seed: int = 0,
    check_rules: bool = False,
) -> CompleteModel:
    """Build the whole model.

    By default an assembly-rule violation is an info warning, not an error: a chain that
    is physically plugged together still needs a model, and the torque margins say what
    the rule only estimates. ``check_rules=True`` raises
    :class:`~common.fabric.exceptions.AssemblyError` instead. An arm that self-intersects
    at q = 0 and has no collision-free pose raises
    :class:`~common.model.algorithm.clearance.SelfCollisionError`, naming the parts."""
    cat = catalogue or default_catalogue()
    if check_rules:
        check_assembly(sequence, cat)
    robot = build_robot(sequence, name=name, catalogue=cat)
    matrix = collision_matrix(robot, samples=samples, seed=seed)
    pose = power_up(robot, matrix)
    limits = arm_limits(robot.kinematics)
    margins = torque_margins(robot, payload_kg, seed=seed)
    dh = sequence_to_dh(sequence, cat)
    info = info_dict(robot, limits, margins, matrix, dh, cat, pose)
    return CompleteModel(
        robot=robot,
        urdf=robot.urdf,
        srdf=srdf_xml(robot, matrix, rest_q=None if pose.rest is None else pose.rest.q_rad),
        collision_matrix=matrix,
        limits=limits,
        limits_yaml=limits_to_yaml(limits),
        dh=dh,
        margins=margins,
        info=MappingProxyType(info),
        power_up=pose,
    )
