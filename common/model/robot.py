"""A sequence as a pinocchio robot: model, data and geometry, from the generated URDF.

This is the fast path for everything numeric (FK, Jacobians, dynamics, collision).
:class:`Robot` bundles what one arm needs; it is immutable apart from pinocchio's
``data`` work buffers, and the algorithms stay pinocchio's free functions::

    robot = build_robot(parse_sequence("H1-H4-L4"))
    pin.forwardKinematics(robot.model, robot.data, q)
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike, NDArray

from common.model.catalogue import Catalogue, default_catalogue
from common.model.kinematics import KinematicModel, build_model
from common.model.sequence import Sequence, model_id
from common.model.urdf import sequence_to_urdf

__all__ = ["Robot", "build_robot", "tool_placement"]

TOOL_FRAME = "tool"


@dataclass(frozen=True)
class Robot:
    """One assembled arm. ``model``/``collision_model`` are pinocchio's; do not mutate them."""

    sequence: Sequence
    model_id: str
    urdf: str
    kinematics: KinematicModel
    model: pin.Model
    data: pin.Data
    collision_model: pin.GeometryModel
    tool_frame_id: int
    joint_frame_ids: tuple[int, ...]

    @property
    def nq(self) -> int:
        return int(self.model.nq)

    @functools.cached_property
    def visual_model(self) -> pin.GeometryModel:
        """Built on first use: the model service never needs it, and it is a third parse of
        the URDF (3 ms of a 6-DoF arm's build, issue 23). Every part's visual has a collision
        twin, so an arm built without geometry has no visual either."""
        if self.collision_model.ngeoms == 0:
            return pin.GeometryModel()
        return pin.buildGeomFromUrdfString(self.model, self.urdf, pin.GeometryType.VISUAL)


def build_robot(
    sequence: Sequence,
    *,
    name: str = "arm",
    catalogue: Catalogue | None = None,
    geometry: bool = True,
) -> Robot:
    """URDF, pinocchio model and (optionally) collision/visual geometry of a sequence."""
    cat = catalogue or default_catalogue()
    urdf = sequence_to_urdf(sequence, name=name, catalogue=cat)
    model = pin.buildModelFromXML(urdf)
    if geometry:
        collision = pin.buildGeomFromUrdfString(model, urdf, pin.GeometryType.COLLISION)
    else:
        collision = pin.GeometryModel()
    kin = build_model(sequence, cat)
    return Robot(
        sequence=sequence,
        model_id=model_id(sequence),
        urdf=urdf,
        kinematics=kin,
        model=model,
        data=model.createData(),
        collision_model=collision,
        tool_frame_id=int(model.getFrameId(TOOL_FRAME)),
        joint_frame_ids=tuple(int(model.getJointId(n)) for n in kin.joint_names),
    )


def tool_placement(robot: Robot, q: ArrayLike) -> pin.SE3:
    """``oMtool`` through pinocchio: about 1-2 µs for 6 joints."""
    q_arr: NDArray[np.float64] = np.asarray(q, dtype=float)
    pin.forwardKinematics(robot.model, robot.data, q_arr)
    return pin.updateFramePlacement(robot.model, robot.data, robot.tool_frame_id)
