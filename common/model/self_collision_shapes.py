"""The parts' shapes, as the collision matrix (:mod:`common.model.self_collision`) asks them.

Bounding spheres (each geometry's radius; sphere centres placed in every sample at once;
link against later links in one array operation), rotational symmetry about a joint's axis
(a pair whose distance a joint's spin cannot change), and the narrow phase: coal's signed
distance of one geometry pair at one sample. Separate from the matrix because none of this
knows MoveIt's rules: it is geometry the rules are decided on, and the part the tests hold
bit for bit against a plain sphere test.
"""

from __future__ import annotations

import math

import coal
import numpy as np
import pinocchio as pin
from numpy.typing import NDArray

from common.model.robot import Robot

__all__ = [
    "_Checker",
    "_bounding_radius",
    "_near_mask",
    "_place",
    "_roundness",
    "_spins_in_place",
]

_Array = NDArray[np.float64]
_Bools = NDArray[np.bool_]
_Ints = NDArray[np.int64]


def _bounding_radius(geometry: coal.CollisionGeometry) -> float:
    if isinstance(geometry, coal.Box):
        return float(np.linalg.norm(geometry.halfSide))
    if isinstance(geometry, coal.Cylinder):
        return math.hypot(geometry.radius, geometry.halfLength)
    if isinstance(geometry, coal.Sphere):
        return float(geometry.radius)
    geometry.computeLocalAABB()
    return float(geometry.aabb_radius + np.linalg.norm(geometry.aabb_center))


def _round_about_z(obj: pin.GeometryObject, frame: pin.SE3) -> bool:
    """True if ``obj``, placed in ``frame``, is a body of revolution about that frame's z axis."""
    if not isinstance(obj.geometry, coal.Cylinder | coal.Sphere):
        return False
    placement = frame * obj.placement
    on_axis = float(np.hypot(*placement.translation[:2])) < 1e-9
    along = isinstance(obj.geometry, coal.Sphere) or abs(abs(placement.rotation[2, 2]) - 1) < 1e-12
    return on_axis and along


def _roundness(robot: Robot) -> tuple[NDArray[np.bool_], NDArray[np.bool_]]:
    """Per geometry: round about its own joint's z axis; round about the next joint's z axis."""
    model, objects = robot.model, robot.collision_model.geometryObjects
    own = np.array([_round_about_z(o, pin.SE3.Identity()) for o in objects], dtype=bool)
    nxt = np.array(
        [
            o.parentJoint + 1 < model.njoints
            and model.parents[o.parentJoint + 1] == o.parentJoint
            and _round_about_z(o, model.jointPlacements[o.parentJoint + 1].inverse())
            for o in objects
        ],
        dtype=bool,
    )
    return own, nxt


def _spins_in_place(own: _Bools, nxt: _Bools, lo: _Ints, hi: _Ints, b_lo: int, b_hi: int) -> bool:
    """True if links on bodies b_lo < b_hi = b_lo + 1 move only by a spin about joint b_hi's
    axis that leaves their distance alone: one of them is round about that axis."""
    return b_hi == b_lo + 1 and (bool(own[hi].all()) or bool(nxt[lo].all()))


class _Checker:
    """Narrow phase: signed distance (m) of one geometry pair at one sample (coal)."""

    def __init__(self, robot: Robot, q: _Array) -> None:
        self.model, self.geometry = robot.model, robot.collision_model
        self.data, self.geometry_data = robot.model.createData(), pin.GeometryData(self.geometry)
        self.objects = self.geometry.geometryObjects
        # boost.python wraps anew on every attribute access (1 µs each): fetch the shapes once.
        self.shapes = [o.geometry for o in self.objects]
        self.placements = self.geometry_data.oMg
        self.q = q
        self.sample = -1
        self.request = coal.DistanceRequest()
        self.queries = 0

    def distance(self, g: int, h: int, s: int) -> float:
        if s != self.sample:  # about 1.5 µs: FK and every geometry placement
            pin.updateGeometryPlacements(
                self.model, self.data, self.geometry, self.geometry_data, self.q[s]
            )
            self.sample = s
        self.queries += 1
        placements, shapes = self.placements, self.shapes
        result = coal.DistanceResult()  # a reused result keeps its old minimum
        return float(
            coal.distance(shapes[g], placements[g], shapes[h], placements[h], self.request, result)
        )


def _near_mask(rows: _Array, radius: _Array, pad: float, i: int, bodies: list[int]) -> _Bools:
    """Link i against every later link at once: (later links, samples), whether their
    spheres come within the padding. Of i's body-mates only sample 0 is ever looked at
    (their distance is the same in every pose), so only that column is computed."""
    later = len(bodies) - i - 1
    other = i + 1  # links come body by body, so i's body-mates follow it directly
    while other < len(bodies) and bodies[other] == bodies[i]:
        other += 1
    out = np.zeros((later, rows.shape[2]), dtype=bool)
    reach = radius[i + 1 :] + radius[i] + pad
    reach2 = reach * reach
    if other > i + 1:  # the same arithmetic as below, so that the result is bit for bit
        diff = rows[i + 1 : other, :, 0] - rows[i, :, 0]
        d2 = (diff[:, 0] * diff[:, 0] + diff[:, 1] * diff[:, 1]) + diff[:, 2] * diff[:, 2]
        out[: other - i - 1, 0] = d2 < reach2[: other - i - 1]
    if other < len(bodies):
        diff = rows[other:] - rows[i]
        d2 = (diff * diff).sum(axis=1)
        out[other - i - 1 :] = d2 < reach2[other - i - 1 :, None]
    return out


def _place(rot: _Array, pos: _Array, body: NDArray[np.int64], local: _Array) -> _Array:
    """World positions of points ``local`` (k, 3) fixed on bodies ``body``, in all samples,
    as rows (k, 3, samples), from the body placements ``rot`` (samples, bodies, 3, 3) and
    ``pos``: three small matrix products per body rather than a gather per point."""
    n = rot.shape[0]
    out = np.empty((len(local), 3, n))
    for b in sorted(set(body.tolist())):  # np.unique would import numpy.ma: 20 ms, once
        idx = np.flatnonzero(body == b)
        by_entry = rot[:, b].reshape(n, 9).T  # row 3a + c: R[:, a, c] over the samples
        for axis in range(3):
            out[idx, axis] = local[idx] @ by_entry[3 * axis : 3 * axis + 3] + pos[:, b, axis]
    return out
