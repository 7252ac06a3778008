"""The arm as the planner sees it: built from URDF (and SRDF) text, as modelgen publishes it.

The planner never needs a sequence: whatever URDF arrives on ``model/urdf`` is planned for,
under the model id that ``model/info`` names. :func:`model_from_sequence` is the shortcut
for tests and benchmarks.

Joint limits: position, velocity (from the rated rpm) and effort (peak torque) come from the
URDF; acceleration and jerk from modelgen's limits file (``model/limits``) when given, else
from :mod:`common.model.limits`' defaults (full speed in 0.5 s, full acceleration in 0.05 s).
Self-collision skips the SRDF's disabled pairs.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass

import numpy as np
import pinocchio as pin
from numpy.typing import NDArray

from common.fabric.exceptions import MessageError
from common.model.limits import ACCELERATION_TIME_S, JERK_TIME_S, limits_from_yaml
from common.model.robot import build_robot
from common.model.sequence import Sequence, model_id, parse_sequence
from common.model.srdf import build_srdf
from common.model.urdf import sequence_to_urdf

__all__ = [
    "SERVO_HEADROOM",
    "JointLimits",
    "PlanningModel",
    "invariant_pairs",
    "load_model",
    "model_from_sequence",
    "srdf_disabled_pairs",
]

TOOL_FRAME = "tool"
#: the planner times motions at this fraction of each joint's rated velocity: a servo that
#: tracks a trajectory lags it and then overshoots a velocity peak (the simulated KA-75+ at
#: the paper's gains: 1.352-1.389 rad/s measured for a 1.278 rad/s peak, 6-9 %, in the chaos
#: runs of 2026-12-25), and the arm's measured speed must stay within the rated one
SERVO_HEADROOM = 0.9

LinkPair = tuple[str, str]


@dataclass(frozen=True)
class JointLimits:
    """Per-joint limits in chain order: rad, rad/s, rad/s², rad/s³ and N·m (peak)."""

    lower_rad: NDArray[np.float64]
    upper_rad: NDArray[np.float64]
    velocity_rad_s: NDArray[np.float64]
    acceleration_rad_s2: NDArray[np.float64]
    jerk_rad_s3: NDArray[np.float64]
    effort_nm: NDArray[np.float64]

    def within(self, q: NDArray[np.float64], tol_rad: float = 1e-9) -> bool:
        return bool(np.all(q >= self.lower_rad - tol_rad) and np.all(q <= self.upper_rad + tol_rad))

    def within_all(self, qs: NDArray[np.float64], tol_rad: float = 1e-9) -> bool:
        """Whether every row of ``qs`` (N, nq) is within the limits."""
        return bool(
            (qs >= self.lower_rad - tol_rad).all() and (qs <= self.upper_rad + tol_rad).all()
        )


@dataclass(frozen=True)
class PlanningModel:
    """One arm model: pinocchio's kinematic/dynamic model, its collision geometry and limits.

    ``disabled_pairs`` are link-name pairs (sorted within the pair) that self-collision
    checking skips: the SRDF's, or :func:`invariant_pairs` without one.
    """

    model_id: str
    urdf: str
    srdf: str | None
    model: pin.Model
    collision_model: pin.GeometryModel
    disabled_pairs: frozenset[LinkPair]
    limits: JointLimits
    joint_names: tuple[str, ...]
    tool_frame_id: int
    #: a collision-free configuration near zero (``model/info`` ``clearance.rest_pose_rad``),
    #: named as the way out of a start in contact; None when the model has none
    rest_pose_rad: tuple[float, ...] | None = None

    @property
    def nq(self) -> int:
        return int(self.model.nq)


def _pair(a: str, b: str) -> LinkPair:
    return (a, b) if a <= b else (b, a)


def srdf_disabled_pairs(srdf: str) -> frozenset[LinkPair]:
    """The ``<disable_collisions link1= link2=>`` pairs of an SRDF text."""
    try:
        root = ET.fromstring(srdf)
    except ET.ParseError as exc:
        raise MessageError(f"SRDF is not valid XML: {exc}") from None
    pairs = set()
    for element in root.iter("disable_collisions"):
        a, b = element.get("link1"), element.get("link2")
        if not a or not b:
            raise MessageError(
                f"SRDF disable_collisions needs link1 and link2, got {element.attrib}"
            )
        pairs.add(_pair(a, b))
    return frozenset(pairs)


def _link_of(model: pin.Model, geom: pin.GeometryObject) -> str:
    return str(model.frames[geom.parentFrame].name)


def invariant_pairs(
    model: pin.Model, collision_model: pin.GeometryModel, samples: int = 24
) -> frozenset[LinkPair]:
    """Link pairs on the two sides of one joint whose distance that joint cannot change.

    This stands in for an SRDF: such a pair is either always in contact (an actuator and its
    output casing) or always at the same distance (a rotationally symmetric part), so checking
    it says nothing about the configuration. Pairs within one rigid body are skipped by
    pinocchio already. Found by turning each joint through its range (``samples`` angles).
    """
    geom = pin.GeometryModel(collision_model)
    geom.addAllCollisionPairs()
    data, gdata = model.createData(), pin.GeometryData(geom)
    by_joint: dict[int, list[int]] = {}
    for index, cp in enumerate(geom.collisionPairs):
        ja = geom.geometryObjects[cp.first].parentJoint
        jb = geom.geometryObjects[cp.second].parentJoint
        child = max(ja, jb)
        if model.parents[child] == min(ja, jb) and child > 0:
            by_joint.setdefault(child, []).append(index)
    distances: dict[int, list[float]] = {i: [] for idx in by_joint.values() for i in idx}
    for joint, indices in by_joint.items():
        iq = model.joints[joint].idx_q
        lo, hi = model.lowerPositionLimit[iq], model.upperPositionLimit[iq]
        for angle in np.linspace(lo, hi, samples):
            q = pin.neutral(model)
            q[iq] = angle
            pin.framesForwardKinematics(model, data, q)
            pin.updateGeometryPlacements(model, data, geom, gdata)
            for index in indices:
                distances[index].append(pin.computeDistance(geom, gdata, index).min_distance)
    # Link pairs are disabled only if every geometry pair between the two links is invariant.
    verdict: dict[LinkPair, bool] = {}
    for index, values in distances.items():
        cp = geom.collisionPairs[index]
        link_pair = _pair(
            _link_of(model, geom.geometryObjects[cp.first]),
            _link_of(model, geom.geometryObjects[cp.second]),
        )
        invariant = max(values) - min(values) < 1e-4 or max(values) <= 1e-6
        verdict[link_pair] = verdict.get(link_pair, True) and invariant
    return frozenset(pair for pair, ok in verdict.items() if ok)


def _dynamic_limits(
    model: pin.Model, joint_names: tuple[str, ...], limits_yaml: str | None
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Acceleration and jerk limits: modelgen's limits file, else the rule of
    :mod:`common.model.limits`."""
    velocity = np.array(model.velocityLimit, dtype=float)
    if limits_yaml is None:
        accel = velocity / ACCELERATION_TIME_S
        return accel, accel / JERK_TIME_S
    arm = limits_from_yaml(limits_yaml)
    by_name = {j.name: j for j in arm.joints}
    missing = [n for n in joint_names if n not in by_name]
    if missing:
        raise MessageError(f"limits file of model {arm.model_id!r} lacks joints {missing}")
    accel = np.array([by_name[n].acceleration_rad_s2 for n in joint_names])
    jerk = np.array([by_name[n].jerk_rad_s3 for n in joint_names])
    return accel, jerk


def load_model(
    urdf: str, model_id_: str, srdf: str | None = None, limits_yaml: str | None = None
) -> PlanningModel:
    """A planning model from URDF text.

    ``srdf`` gives the disabled collision pairs (else :func:`invariant_pairs`);
    ``limits_yaml`` (modelgen's ``model/limits``) the acceleration and jerk limits.
    """
    try:
        model = pin.buildModelFromXML(urdf)
        collision = pin.buildGeomFromUrdfString(model, urdf, pin.GeometryType.COLLISION)
    except (RuntimeError, ValueError) as exc:
        raise MessageError(f"URDF of model {model_id_!r} cannot be loaded: {exc}") from None
    if not model.existFrame(TOOL_FRAME):
        raise MessageError(f"URDF of model {model_id_!r} has no {TOOL_FRAME!r} frame")
    if any(model.joints[j].nq != 1 for j in range(1, model.njoints)):
        raise MessageError(f"model {model_id_!r}: the planner supports 1-DoF joints only")
    disabled = srdf_disabled_pairs(srdf) if srdf is not None else invariant_pairs(model, collision)
    joint_names = tuple(str(n) for n in list(model.names)[1:])
    accel, jerk = _dynamic_limits(model, joint_names, limits_yaml)
    limits = JointLimits(
        lower_rad=np.array(model.lowerPositionLimit, dtype=float),
        upper_rad=np.array(model.upperPositionLimit, dtype=float),
        velocity_rad_s=SERVO_HEADROOM * np.array(model.velocityLimit, dtype=float),
        acceleration_rad_s2=accel,
        jerk_rad_s3=jerk,
        effort_nm=np.array(model.effortLimit, dtype=float),
    )
    return PlanningModel(
        model_id=model_id_,
        urdf=urdf,
        srdf=srdf,
        model=model,
        collision_model=collision,
        disabled_pairs=disabled,
        limits=limits,
        joint_names=joint_names,
        tool_frame_id=int(model.getFrameId(TOOL_FRAME)),
    )


def model_from_sequence(sequence: str | Sequence) -> PlanningModel:
    """The planning model of a sequence, with the URDF and SRDF that modelgen publishes."""
    seq = parse_sequence(sequence) if isinstance(sequence, str) else sequence
    srdf, _ = build_srdf(build_robot(seq))
    return load_model(sequence_to_urdf(seq), model_id(seq), srdf)
