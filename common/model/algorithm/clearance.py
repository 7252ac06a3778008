"""Self-clearance of a pose, and the rest pose: where an assembled arm can physically be.

The pairs are the planner's self-collision pairs (``services/planner/collision.py``): every
pair of collision geometries on different rigid bodies whose links the SRDF leaves enabled.
The *clearance* of a pose is the smallest signed distance over them (negative: the depth by
which two parts pass into each other). A pose is

``clear``
    when every pair is at least the padding apart (5 mm, the SRDF's and the planner's);
``padding``
    when some pair is closer than that but none touches: the arm can be there, and the
    planner moves it out;
``contact``
    when some pair touches or overlaps (signed distance <= ``CONTACT_TOL_M``): no real arm
    can be there.

At power-up an arm is at q = 0 when q = 0 is clear; else it is at the *rest pose*: a
configuration near zero that clears the padding by ``REST_MARGIN_M`` more, found
deterministically. (An arm at q = 0 inside the padding could be there, but it would start
every plan inside the padding; the rest pose is as real, and clear.)

:func:`power_up` finds it by a push-out from q = 0: damped least squares on the signed
distances of the pairs that are too close (their gradients from pinocchio's Jacobians at
coal's witness points). Where that stalls (deep overlaps that pull against each other, or
a pair whose distance is smallest at q = 0 itself, so that its gradient vanishes), the
nearest free pose among fixed, seeded samples of growing size (0.2 rad to 3 rad) is taken.
Either way each joint then moves back towards zero as far as the clearance allows. An arm
for which nothing is found has no collision-free pose we can find, and is refused with
:class:`SelfCollisionError`, which names the parts, the modules and the depth::

    at q = 0, module 3's actuator passes 37 mm into module 5's link
"""

from __future__ import annotations

import math
import re
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike, NDArray

from common.fabric.exceptions import MoirsError
from common.model.robot import Robot
from common.model.sequence import format_sequence
from common.model.srdf import CONTACT_TOL_M, CollisionMatrix

__all__ = [
    "REST_MARGIN_M",
    "Clearance",
    "PairDistance",
    "PowerUp",
    "SelfChecker",
    "SelfCollisionError",
    "power_up",
    "rest_pose",
]

#: the rest pose clears the padding by this much more, so that rounding never puts it back in
REST_MARGIN_M = 0.001
#: the push-out's largest joint step per iteration, rad
_MAX_STEP_RAD = 0.15
_ITERATIONS = 40
#: a pair gradient below this (m/rad) is flat: the push-out probes instead of stepping
_FLAT = 1e-3
_PROBE_RAD = (0.05, 0.1, 0.2, 0.4, 0.8)
#: the fallback search: this many seeded poses per scale (rad)
_STARTS_PER_SCALE = 64
_SCALES_RAD = (0.2, 0.35, 0.5, 0.75, 1.0, 1.5, 2.0, 3.0)
_SEED = 12
PART_NAMES = {
    "twist": "twist unit",
    "casing_in": "input casing",
    "actuator": "actuator",
    "casing_out": "output casing",
    "link": "link",
}
_LINK_RE = re.compile(r"^j(\d+)_(.+)$")
_Array = NDArray[np.float64]


class SelfCollisionError(MoirsError, ValueError):
    """An arm with no collision-free pose: refused at assembly. ``clearance`` is q = 0's."""

    def __init__(self, message: str, clearance: Clearance) -> None:
        super().__init__(message)
        self.clearance = clearance


def _mm(distance_m: float) -> str:
    mm = abs(distance_m) * 1e3
    return f"{mm:.0f} mm" if mm >= 9.95 else f"{mm:.1f} mm"


@dataclass(frozen=True, slots=True)
class PairDistance:
    """Two parts and their signed distance (m; negative = overlap depth)."""

    link1: str
    link2: str
    distance_m: float

    @staticmethod
    def _module_part(link: str) -> tuple[int, str]:
        match = _LINK_RE.match(link)
        if match is None:  # not one of our URDF's part links: name it as it is
            return 0, link
        return int(match.group(1)), PART_NAMES.get(match.group(2), match.group(2))

    @property
    def module1(self) -> int:
        return self._module_part(self.link1)[0]

    @property
    def module2(self) -> int:
        return self._module_part(self.link2)[0]

    def describe(self, padding_m: float) -> str:
        """``module 3's actuator passes 37 mm into module 5's link``, or how far apart."""
        (m1, p1), (m2, p2) = self._module_part(self.link1), self._module_part(self.link2)
        a, b = f"module {m1}'s {p1}", f"module {m2}'s {p2}"
        if self.distance_m < -CONTACT_TOL_M:
            return f"{a} passes {_mm(self.distance_m)} into {b}"
        if self.distance_m <= CONTACT_TOL_M:
            return f"{a} touches {b}"
        return f"{a} is {_mm(self.distance_m)} from {b}, inside the {padding_m * 1e3:g} mm padding"

    def to_dict(self, padding_m: float) -> dict[str, Any]:
        return {
            "link1": self.link1,
            "link2": self.link2,
            "module1": self.module1,
            "module2": self.module2,
            "distance_m": self.distance_m,
            "message": self.describe(padding_m),
        }


@dataclass(frozen=True)
class Clearance:
    """The self-clearance of one pose. ``near``: link pairs closer than the padding, nearest
    first; ``distance_m``: the smallest signed distance (inf when no pair is checked)."""

    q_rad: tuple[float, ...]
    distance_m: float
    padding_m: float
    near: tuple[PairDistance, ...]

    @property
    def state(self) -> str:
        if self.distance_m <= CONTACT_TOL_M:
            return "contact"
        return "padding" if self.distance_m < self.padding_m else "clear"

    def message(self, where: str = "q = 0", most: int = 3) -> str:
        if not self.near:
            clearance = "no checked pair" if math.isinf(self.distance_m) else _mm(self.distance_m)
            return f"at {where}, the arm is clear of itself ({clearance})"
        parts = [p.describe(self.padding_m) for p in self.near[:most]]
        more = f" (and {len(self.near) - most} more pairs)" if len(self.near) > most else ""
        return f"at {where}, " + "; ".join(parts) + more


class SelfChecker:
    """The planner's self-collision pairs of one arm: distances and their gradients."""

    def __init__(self, robot: Robot, matrix: CollisionMatrix) -> None:
        self.model = robot.model
        self.data = robot.model.createData()
        self.padding_m = matrix.padding_m
        self.geometry = pin.GeometryModel(robot.collision_model)
        objects = self.geometry.geometryObjects
        frames = robot.model.frames
        link = [str(frames[o.parentFrame].name) for o in objects]
        of_link: dict[str, list[int]] = {}
        for g, name in enumerate(link):
            of_link.setdefault(name, []).append(g)
        # Only the enabled link pairs' geometries: a handful, not every geometry pair.
        pairs = sorted(
            (min(a, b), max(a, b))
            for l1, l2 in matrix.enabled
            for a in of_link.get(l1, ())
            for b in of_link.get(l2, ())
            if objects[a].parentJoint != objects[b].parentJoint
        )
        for a, b in pairs:
            self.geometry.addCollisionPair(pin.CollisionPair(a, b))
        self.geometry_data = pin.GeometryData(self.geometry)
        self._margin = math.nan
        self._pairs = np.array(pairs, dtype=int).reshape(-1, 2)
        self._joint = np.array([o.parentJoint for o in objects], dtype=int)
        self._links = [(link[a], link[b]) for a, b in pairs]
        self.lower = robot.model.lowerPositionLimit.copy()
        self.upper = robot.model.upperPositionLimit.copy()
        self.nq = robot.nq

    @property
    def pair_count(self) -> int:
        return len(self._pairs)

    def distances(self, q: _Array) -> _Array:
        """Signed distance (m) of every pair at ``q``."""
        if not len(self._pairs):
            return np.zeros(0)
        pin.computeDistances(self.model, self.data, self.geometry, self.geometry_data, q)
        return np.array([r.min_distance for r in self.geometry_data.distanceResults])

    def gradients(self, q: _Array, rows: NDArray[np.int64]) -> _Array:
        """d(distance)/dq of pairs ``rows`` at ``q`` (after :meth:`distances` at the same q).

        The distance is n . (p2 - p1) for coal's witness points p1, p2 and normal n (from
        the first geometry to the second), so its gradient is n . (J2(p2) - J1(p1)), with the
        point Jacobians from pinocchio's joint Jacobians."""
        pin.computeJointJacobians(self.model, self.data, q)
        out = np.zeros((len(rows), self.nq))
        cache: dict[int, _Array] = {}

        def point_jacobian(joint: int, point: _Array) -> _Array:
            if joint not in cache:
                cache[joint] = pin.getJointJacobian(
                    self.model, self.data, joint, pin.LOCAL_WORLD_ALIGNED
                )
            jac = cache[joint]
            lever = point - self.data.oMi[joint].translation
            return jac[:3] - pin.skew(lever) @ jac[3:]

        for k, row in enumerate(rows):
            result = self.geometry_data.distanceResults[int(row)]
            a, b = self._pairs[row]
            normal = np.asarray(result.normal)
            out[k] = normal @ (
                point_jacobian(int(self._joint[b]), np.asarray(result.getNearestPoint2()))
                - point_jacobian(int(self._joint[a]), np.asarray(result.getNearestPoint1()))
            )
        return out

    def is_free(self, q: _Array, target_m: float) -> bool:
        """Whether every pair is at least ``target_m`` apart at ``q`` (stops at the first
        that is not: coal's collision test with ``target_m`` as security margin)."""
        if not len(self._pairs):
            return True
        if self._margin != target_m:
            for request in self.geometry_data.collisionRequests:
                request.security_margin = target_m
            self._margin = target_m
        return not pin.computeCollisions(
            self.model, self.data, self.geometry, self.geometry_data, q, True
        )

    def clearance(self, q: ArrayLike, d: _Array | None = None) -> Clearance:
        q_arr = np.asarray(q, dtype=float)
        dist = self.distances(q_arr) if d is None else d
        by_link: dict[tuple[str, str], float] = {}
        for k in np.flatnonzero(dist < self.padding_m):
            pair = self._links[int(k)]
            by_link[pair] = min(by_link.get(pair, math.inf), float(dist[k]))
        near = sorted(
            (PairDistance(a, b, v) for (a, b), v in by_link.items()), key=lambda p: p.distance_m
        )
        return Clearance(
            q_rad=tuple(float(x) for x in q_arr),
            distance_m=float(dist.min()) if dist.size else math.inf,
            padding_m=self.padding_m,
            near=tuple(near),
        )

    def push_out(self, start: _Array, target_m: float) -> _Array | None:
        """A pose near ``start`` with every pair at least ``target_m`` apart, or None."""
        q = np.clip(start, self.lower, self.upper)
        best, stalled = -math.inf, 0
        for _ in range(_ITERATIONS):
            d = self.distances(q)
            worst = float(d.min()) if d.size else math.inf
            if worst >= target_m:
                return q
            if worst > best + 1e-5:
                best, stalled = worst, 0
            else:
                stalled += 1
                if stalled >= 6:
                    return None
            # Pairs a little beyond the target join in, so that a step does not push them in.
            rows = np.flatnonzero(d < target_m + 0.002)
            grad = self.gradients(q, rows)
            if np.linalg.norm(grad[np.argmin(d[rows])]) < _FLAT:
                # The nearest pair is at its closest here (its gradient vanishes, say a link
                # passing right over a casing): probe each joint both ways, take the best.
                probed = self._probe(q)
                if probed is q:
                    return None  # no single joint gains clearance: leave it to the search
                q = probed
                continue
            want = np.maximum(target_m + 0.0005 - d[rows], 0.0)
            dq = grad.T @ np.linalg.solve(grad @ grad.T + 1e-4 * np.eye(len(rows)), want)
            largest = float(np.abs(dq).max())
            if largest < 1e-9:
                return None  # no joint moves these pairs apart
            q = np.clip(q + dq * min(1.0, _MAX_STEP_RAD / largest), self.lower, self.upper)
        d = self.distances(q)
        return q if not d.size or float(d.min()) >= target_m else None

    def min_distance(self, q: _Array) -> float:
        """The smallest signed distance at ``q`` (pinocchio names the nearest pair)."""
        if not len(self._pairs):
            return math.inf
        nearest = pin.computeDistances(self.model, self.data, self.geometry, self.geometry_data, q)
        return float(self.geometry_data.distanceResults[nearest].min_distance)

    def _probe(self, q: _Array) -> _Array:
        """One joint turned one way, by the smallest of growing steps that gains clearance
        (the best such joint and way), or ``q`` if none does."""
        now = self.min_distance(q)
        for step in _PROBE_RAD:
            trials = [
                np.clip(q + sign * step * np.eye(self.nq)[j], self.lower, self.upper)
                for j in range(self.nq)
                for sign in (1.0, -1.0)
            ]
            gains = [self.min_distance(t) for t in trials]
            best = int(np.argmax(gains))
            if gains[best] > now + 1e-4:
                return trials[best]
        return q


def _shrink(checker: SelfChecker, q: _Array, centre: _Array, target_m: float) -> _Array:
    """Move each joint back towards ``centre`` as far as the clearance allows: all the way if
    it can, else by bisection of its offset (six halvings)."""
    for j in range(len(q)):
        free, blocked = q[j] - centre[j], 0.0  # offsets from centre: clear, not known clear
        for k in range(7):
            trial = q.copy()
            trial[j] = centre[j] + (0.0 if k == 0 else 0.5 * (free + blocked))
            if checker.min_distance(trial) >= target_m:
                free = trial[j] - centre[j]
                if k == 0:
                    break
            elif k > 0:
                blocked = trial[j] - centre[j]
        q = q.copy()
        q[j] = centre[j] + free
    return q


def rest_pose(checker: SelfChecker, near: ArrayLike | None = None) -> _Array | None:
    """A pose close to ``near`` (default q = 0) that clears the padding, or None.

    Deterministic: the push-out from ``near``; else, of ``_STARTS_PER_SCALE`` seeded poses
    around it per scale, smallest scale first, the nearest free one. Either way then
    :func:`_shrink`."""
    centre = np.zeros(checker.nq) if near is None else np.asarray(near, dtype=float)
    target = checker.padding_m + REST_MARGIN_M
    found = checker.push_out(centre, target)
    if found is not None:
        return _shrink(checker, found, centre, target)
    # The push-out stalls where deep overlaps pull against each other.
    rng = np.random.default_rng(_SEED)
    for scale in _SCALES_RAD:
        starts = centre + scale * rng.uniform(-1.0, 1.0, (_STARTS_PER_SCALE, checker.nq))
        starts = np.clip(starts, checker.lower, checker.upper)
        free = [q for q in starts if checker.is_free(q, target)]
        if free:
            best = min(free, key=lambda q: float(np.linalg.norm(q - centre)))
            return _shrink(checker, best, centre, target)
    return None


@dataclass(frozen=True)
class PowerUp:
    """q = 0's clearance, the rest pose (when q = 0 is not clear) and the power-up pose."""

    zero: Clearance
    rest: Clearance | None
    q_rad: tuple[float, ...]
    time_s: float
    where: str = "q = 0"

    def message(self) -> str:
        text = self.zero.message(self.where)
        if self.rest is None:
            return text
        deg = ", ".join(f"{math.degrees(v):.1f}" for v in self.rest.q_rad)
        return f"{text}; it powers up at the rest pose [{deg}] deg instead"

    def to_dict(self) -> dict[str, Any]:
        zero = self.zero
        return {
            "padding_m": zero.padding_m,
            "state": zero.state,
            "distance_m": None if math.isinf(zero.distance_m) else zero.distance_m,
            "pairs": [p.to_dict(zero.padding_m) for p in zero.near],
            "rest_pose_rad": None if self.rest is None else list(self.rest.q_rad),
            "rest_distance_m": None
            if self.rest is None or math.isinf(self.rest.distance_m)
            else self.rest.distance_m,
            "power_up_rad": list(self.q_rad),
            "message": self.message(),
        }


def power_up(robot: Robot, matrix: CollisionMatrix, *, near: ArrayLike | None = None) -> PowerUp:
    """Where the arm is at power-up: q = 0 if that is clear, else the rest pose.

    With ``near`` (say, the joints that stayed when a module was plugged), that pose takes
    the place of q = 0. Raises :class:`SelfCollisionError` if q = 0 is in contact and no
    collision-free pose is found."""
    t0 = time.perf_counter()
    checker = SelfChecker(robot, matrix)
    start = np.zeros(robot.nq) if near is None else np.asarray(near, dtype=float)
    zero = checker.clearance(start)
    rest = None
    if zero.state != "clear":
        q = rest_pose(checker, start)
        if q is None:
            if zero.state == "contact":
                raise SelfCollisionError(
                    f"{format_sequence(robot.sequence)}: refused at assembly, no collision-free "
                    f"pose found near {_where(near)}: " + zero.message(_where(near)),
                    zero,
                )
        else:
            rest = checker.clearance(q)
    pose = zero.q_rad if rest is None else rest.q_rad
    return PowerUp(zero, rest, pose, time.perf_counter() - t0, _where(near))


def _where(near: ArrayLike | None) -> str:
    if near is None:
        return "q = 0"
    deg = ", ".join(f"{math.degrees(v):.1f}" for v in np.asarray(near, dtype=float))
    return f"q = [{deg}] deg"
