"""What the viewer knows about an arm, read from its URDF alone.

The viewer shows whatever URDF modelgen puts (or ``moirs view --sequence`` builds), so it
does not need the sequence: pinocchio gives the joint frames and the tool trace, and the
URDF's ``<!-- moirs: SEQUENCE -->`` comment, when present, names the sequence.
"""

from __future__ import annotations

import re
from collections.abc import Sequence as Seq
from dataclasses import dataclass

import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike, NDArray

from common.fabric.exceptions import MessageError
from viewer.render import ViewerError

__all__ = ["TOOL_FRAME", "ArmModel", "joint_frames", "order_q", "tool_trace"]

TOOL_FRAME = "tool"
_SEQUENCE_COMMENT = re.compile(r"<!--\s*moirs:\s*(.*?)\s*-->")


@dataclass(frozen=True)
class ArmModel:
    """An arm to show: its URDF text, joint names and limits (rad), and a pinocchio model."""

    urdf: str
    robot_name: str
    sequence: str | None
    joint_names: tuple[str, ...]
    lower_rad: tuple[float, ...]
    upper_rad: tuple[float, ...]
    model: pin.Model
    tool_frame_id: int | None

    @property
    def dof(self) -> int:
        return len(self.joint_names)

    @classmethod
    def from_urdf(cls, urdf: str) -> ArmModel:
        """Parse a URDF; raises :class:`ViewerError` naming what is wrong with it."""
        try:
            model = pin.buildModelFromXML(urdf)
        except Exception as exc:  # pinocchio raises ValueError or RuntimeError on bad XML
            raise ViewerError(f"the URDF cannot be read: {exc}") from None
        names = tuple(model.names[1:])
        lower = tuple(float(x) for x in model.lowerPositionLimit)
        upper = tuple(float(x) for x in model.upperPositionLimit)
        if model.nq != len(names):
            raise ViewerError(
                f"{model.name}: only revolute joints are supported, got nq={model.nq} for "
                f"{len(names)} joints"
            )
        found = _SEQUENCE_COMMENT.search(urdf)
        tool_id = model.getFrameId(TOOL_FRAME) if model.existFrame(TOOL_FRAME) else None
        return cls(
            urdf, model.name, found.group(1) if found else None, names, lower, upper, model, tool_id
        )


def order_q(arm: ArmModel, names: Seq[str], positions: Seq[float]) -> NDArray[np.float64]:
    """Joint angles (rad) in the arm's joint order, from a message's ``names`` and ``positions``.

    Raises :class:`MessageError` when a joint of the arm is missing from ``names``.
    """
    by_name = dict(zip(names, positions, strict=True))
    missing = [name for name in arm.joint_names if name not in by_name]
    if missing:
        raise MessageError(
            f"joint values for {list(names)} do not cover {arm.robot_name}'s joints "
            f"{list(arm.joint_names)}: missing {missing}"
        )
    return np.array([float(by_name[name]) for name in arm.joint_names])


def _check(arm: ArmModel, q: ArrayLike) -> NDArray[np.float64]:
    q_rad = np.asarray(q, dtype=float).reshape(-1)
    if q_rad.shape != (arm.dof,):
        raise MessageError(
            f"expected {arm.dof} joint angles for {arm.robot_name}, got {q_rad.size}"
        )
    return q_rad


def joint_frames(arm: ArmModel, q: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Positions (n, 3) in metres and orientations (n, 4) as w, x, y, z of the joint frames."""
    data = arm.model.createData()
    pin.forwardKinematics(arm.model, data, _check(arm, q))
    positions = np.array([data.oMi[i].translation for i in range(1, arm.model.njoints)])
    wxyz = np.array([_wxyz(data.oMi[i].rotation) for i in range(1, arm.model.njoints)])
    return positions.reshape(-1, 3), wxyz.reshape(-1, 4)


def tool_trace(arm: ArmModel, qs: ArrayLike) -> NDArray[np.float64]:
    """Tool positions (m, 3) in metres for each configuration of ``qs`` (m, n)."""
    if arm.tool_frame_id is None:
        raise ViewerError(f"{arm.robot_name} has no frame named {TOOL_FRAME!r}")
    data = arm.model.createData()
    out = []
    for q in np.asarray(qs, dtype=float).reshape(-1, arm.dof):
        pin.forwardKinematics(arm.model, data, q)
        out.append(pin.updateFramePlacement(arm.model, data, arm.tool_frame_id).translation.copy())
    return np.array(out).reshape(-1, 3)


def _wxyz(rotation: NDArray[np.float64]) -> NDArray[np.float64]:
    x, y, z, w = pin.Quaternion(rotation).coeffs()
    return np.array([w, x, y, z])
