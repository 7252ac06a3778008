"""SRDF of an arm: the group ``arm``, the named state ``home`` and the collision matrix.

This module writes the SRDF text and reads it back through pinocchio. The matrix itself
(which pairs are ``Adjacent``, ``Always`` or ``Never``, and how they are found) is computed by
:mod:`common.model.self_collision`; its names are re-exported here, where the model, the
planner, the benchmarks and the tests import them.
"""

from __future__ import annotations

from xml.sax.saxutils import quoteattr

import numpy as np
import pinocchio as pin
from numpy.typing import NDArray

from common.model.robot import TOOL_FRAME, Robot
from common.model.self_collision import (
    CONTACT_TOL_M,
    CollisionMatrix,
    DisabledPair,
    collision_matrix,
    sample_configurations,
)
from common.model.self_collision_shapes import _near_mask as _near_mask
from common.model.self_collision_shapes import _place as _place

__all__ = [
    "CONTACT_TOL_M",
    "CollisionMatrix",
    "DisabledPair",
    "build_srdf",
    "collision_matrix",
    "collision_model_from_srdf",
    "sample_configurations",
    "srdf_xml",
]

GROUP = "arm"
HOME = "home"
REST = "rest"
_Array = NDArray[np.float64]


def srdf_xml(
    robot: Robot,
    matrix: CollisionMatrix,
    home_q: _Array | None = None,
    rest_q: tuple[float, ...] | _Array | None = None,
) -> str:
    """The SRDF text: group ``arm`` (chain base_link -> tool), state ``home``, disabled pairs.

    ``rest_q``, when given, is a second named state ``rest``: the collision-free pose near
    zero of an arm whose home pose is not clear (:mod:`common.model.algorithm.clearance`)."""
    q0 = np.zeros(robot.nq) if home_q is None else np.asarray(home_q, dtype=float)
    name = robot.model.name
    out = [
        '<?xml version="1.0"?>',
        f"<!-- moirs: {robot.sequence}; collision matrix from {matrix.samples} samples, "
        f"seed {matrix.seed}, padding {matrix.padding_m} m -->",
        f"<robot name={quoteattr(name)}>",
        f'  <group name="{GROUP}"><chain base_link="base_link" tip_link="{TOOL_FRAME}"/></group>',
    ]
    states = [(HOME, q0)] if rest_q is None else [(HOME, q0), (REST, np.asarray(rest_q, float))]
    for state, values in states:
        out.append(f'  <group_state name="{state}" group="{GROUP}">')
        out += [
            f'    <joint name="{joint}" value="{float(v)!r}"/>'
            for joint, v in zip(robot.kinematics.joint_names, values, strict=True)
        ]
        out.append("  </group_state>")
    out += [
        f'  <disable_collisions link1="{p.link1}" link2="{p.link2}" reason="{p.reason}"/>'
        for p in matrix.disabled
    ]
    out.append("</robot>\n")
    return "\n".join(out)


def build_srdf(robot: Robot, **options: float) -> tuple[str, CollisionMatrix]:
    """SRDF text and the collision matrix behind it; ``options`` go to :func:`collision_matrix`."""
    matrix = collision_matrix(robot, **options)  # type: ignore[arg-type]
    return srdf_xml(robot, matrix), matrix


def collision_model_from_srdf(robot: Robot, srdf: str) -> pin.GeometryModel:
    """A copy of the collision model with every pair, minus those the SRDF disables.

    This goes through pinocchio's own SRDF reader, as a planner would.
    """
    geometry = pin.GeometryModel(robot.collision_model)
    geometry.addAllCollisionPairs()
    pin.removeCollisionPairsFromXML(robot.model, geometry, srdf)
    return geometry
