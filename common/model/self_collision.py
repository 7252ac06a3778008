"""The collision matrix of an arm: which link pairs a planner need not check, and why.

The disabled collision pairs are found the way MoveIt's set-up assistant finds them
(``compute_default_collisions.cpp``), per pair of links that carry geometry:

``Adjacent``
    the links are joined by a joint (through geometry-less links, as MoveIt does);
``Always``
    the links touch in at least ``always_fraction`` (95 %) of the first ``always_trials``
    (200) samples. "Touch" means a signed distance of at most ``CONTACT_TOL_M``: parts
    that sit on each other, such as an actuator and its output casing, are not treated as
    free just because the distance rounds to +1e-12;
``Never``
    no sample of ``samples`` (2,000 by default, seeded, uniform within the joint limits)
    brings them closer than ``padding_m`` (5 mm). MoveIt uses no padding; ours makes a
    pair that grazes in some sample stay enabled, so that a fresh sample is very unlikely
    to find a collision in a pair we disabled.

Unlike MoveIt, a pair in collision at the zero pose (MoveIt's ``Default``) is *not*
disabled for that reason alone; it is reported in :attr:`CollisionMatrix.home_collisions`.

Speed (issues 13, 23): pairs on one rigid body are tested once, at the home pose. Others
go through bounding spheres over all samples at once (numpy: centres as (part, xyz, sample)
rows, each link against every later link in one array operation), then the narrow phase
(coal signed distance) with a *certificate*: a distance ``d`` at sample ``s`` proves every
sample ``s'`` with ``sum_k rho_k |q_k(s') - q_k(s)| < d - padding`` free too, ``rho_k``
bounding how fast a point of the distal part moves per radian of joint ``k``. So a pair with
clearance costs a handful of distance queries, not 2,000; a pair stops being tested as soon
as its status is known. Any change here must leave the matrix identical, query for query.

The matrix is its own module because more than the SRDF (:mod:`common.model.srdf`, which only
writes it out) reads it: the self-clearance and rest pose
(:mod:`common.model.algorithm.clearance`), the model info and the simulator's power-up pose.
What it asks of the parts' shapes (spheres, symmetry, coal's distance) is in
:mod:`common.model.self_collision_shapes`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pinocchio as pin
from numpy.random import default_rng  # numpy imports it lazily: 10 ms at the first build
from numpy.typing import NDArray

from common.model.algorithm.dynamics import batch_joint_placements
from common.model.robot import Robot
from common.model.self_collision_shapes import (
    _bounding_radius,
    _Checker,
    _near_mask,
    _place,
    _roundness,
    _spins_in_place,
)

__all__ = [
    "CONTACT_TOL_M",
    "CollisionMatrix",
    "DisabledPair",
    "collision_matrix",
    "sample_configurations",
]

CONTACT_TOL_M = 1e-4
_Array = NDArray[np.float64]
_Bools = NDArray[np.bool_]
_Ints = NDArray[np.int64]


@dataclass(frozen=True, slots=True)
class DisabledPair:
    """A link pair the planner need not check; ``reason`` is MoveIt's word for why."""

    link1: str
    link2: str
    reason: str  # Adjacent | Always | Never


@dataclass(frozen=True, slots=True)
class CollisionMatrix:
    """The outcome of the sampling, with what it cost."""

    links: tuple[str, ...]
    disabled: tuple[DisabledPair, ...]
    enabled: tuple[tuple[str, str], ...]
    home_collisions: tuple[tuple[str, str], ...]
    samples: int
    seed: int
    padding_m: float
    distance_queries: int

    def reasons(self) -> dict[str, int]:
        out = {"Adjacent": 0, "Always": 0, "Never": 0}
        for pair in self.disabled:
            out[pair.reason] += 1
        return out


def sample_configurations(model: pin.Model, samples: int, seed: int) -> _Array:
    """``samples`` configurations, uniform within the joint limits, from ``seed``: (samples, nq)."""
    rng = default_rng(seed)
    return rng.uniform(model.lowerPositionLimit, model.upperPositionLimit, (samples, model.nq))


def _link_parents(model: pin.Model, geometric: set[str]) -> dict[str, str]:
    """Nearest ancestor link that carries geometry, for each geometric link (MoveIt's graph)."""
    out: dict[str, str] = {}
    for frame in model.frames:
        if frame.type != pin.FrameType.BODY or frame.name not in geometric:
            continue
        cursor = frame
        while True:
            joint_frame = model.frames[cursor.parentFrame]
            parent = model.frames[joint_frame.parentFrame]
            if parent.name == cursor.name or joint_frame.name == "universe":
                break
            if parent.type == pin.FrameType.BODY and parent.name in geometric:
                out[frame.name] = parent.name
                break
            cursor = parent
    return out


_NONE = np.zeros(0, dtype=np.int64)
_HOME = np.zeros(1, dtype=np.int64)


def collision_matrix(
    robot: Robot,
    *,
    samples: int = 2000,
    seed: int = 0,
    padding_m: float = 0.005,
    always_fraction: float = 0.95,
    always_trials: int = 200,
) -> CollisionMatrix:
    """Classify every pair of geometric links as Adjacent, Always, Never or enabled."""
    if samples < 1 or always_trials < 1:
        raise ValueError(f"samples={samples}, always_trials={always_trials}: expected >= 1")
    model, objects = robot.model, robot.collision_model.geometryObjects
    link_of = [model.frames[o.parentFrame].name for o in objects]
    body_of = np.array([o.parentJoint for o in objects], dtype=np.int64)
    by_link: dict[str, list[int]] = {}
    for g, name in enumerate(link_of):
        by_link.setdefault(name, []).append(g)
    links = tuple(by_link)
    geoms = [np.array(gs) for gs in by_link.values()]
    adjacent = {frozenset(p) for p in _link_parents(model, set(links)).items()}

    q = sample_configurations(model, samples, seed)
    q[0] = 0.0  # sample 0 is the home pose: it doubles as MoveIt's default-state check
    rot, pos = batch_joint_placements(model, q)
    centre = np.array([o.placement.translation for o in objects]).reshape(-1, 3)
    radius = np.array([_bounding_radius(o.geometry) for o in objects])
    world_rows = _place(rot, pos, body_of, centre)
    # One sphere per link around its geometries' spheres: the first, cheapest filter.
    link_centre = np.stack([centre[gs].mean(axis=0) for gs in geoms])
    link_radius = np.array(
        [
            (np.linalg.norm(centre[gs] - c, axis=1) + radius[gs]).max()
            for gs, c in zip(geoms, link_centre, strict=True)
        ]
    )
    link_body = body_of[[gs[0] for gs in geoms]]
    link_rows = _place(rot, pos, link_body, link_centre)
    round_own, round_next = _roundness(robot)
    checker = _Checker(robot, q)
    offsets = np.array(
        [np.linalg.norm(model.jointPlacements[j].translation) for j in range(model.njoints)]
    )
    ctx = _Context(checker, q, world_rows, radius, offsets, body_of, padding_m, round_next)
    trials = min(always_trials, samples)

    disabled: list[DisabledPair] = []
    enabled: list[tuple[str, str]] = []
    home: list[tuple[str, str]] = []
    bodies = [int(b) for b in link_body]
    for i, l1 in enumerate(links):
        near_mask = _near_mask(link_rows, link_radius, padding_m, i, bodies)
        hit = np.logical_or.reduce(near_mask, axis=1).tolist()
        for j in range(i + 1, len(links)):
            l2 = links[j]
            is_adjacent = frozenset((l1, l2)) in adjacent
            if not hit[j - i - 1]:  # never near: no sample to look at, nothing touches
                disabled.append(DisabledPair(l1, l2, "Adjacent" if is_adjacent else "Never"))
                continue
            b1, b2 = bodies[i], bodies[j]
            g1, g2 = (geoms[i], geoms[j]) if b1 <= b2 else (geoms[j], geoms[i])
            # One rigid body, or one joint between and a link round about that joint's axis:
            # the distance is the same in every pose, so the home pose decides.
            same_body = b1 == b2 or _spins_in_place(
                round_own, round_next, g1, g2, min(b1, b2), max(b1, b2)
            )
            mask = near_mask[j - i - 1]
            # Adjacent and same-body pairs need only the home pose (sample 0).
            if is_adjacent or same_body:
                events = ctx.events(g1, g2, _HOME if mask[0] else _NONE)
            else:
                events = ctx.events(g1, g2, np.flatnonzero(mask))
            touching_home = ctx.touching(events, 0)
            if touching_home:
                home.append((l1, l2))
            if is_adjacent:
                reason: str | None = "Adjacent"
            elif same_body:
                reason = "Always" if touching_home else "Never"
            else:
                reason = ctx.classify(events, always_fraction, trials)
            if reason is None:
                enabled.append((l1, l2))
            else:
                disabled.append(DisabledPair(l1, l2, reason))
    keep = set(enabled)
    return CollisionMatrix(
        links=links,
        disabled=tuple(disabled),
        enabled=tuple(enabled),
        home_collisions=tuple(p for p in home if p in keep),
        samples=samples,
        seed=seed,
        padding_m=padding_m,
        distance_queries=ctx.checker.queries,
    )


#: (proximal geometry, distal geometry, samples where their bounding spheres come near)
_Events = list[tuple[int, int, NDArray[np.int64]]]


@dataclass
class _Context:
    checker: _Checker
    q: _Array
    world_rows: _Array  # (geometry, 3, sample): bounding-sphere centres
    radius: _Array
    offsets: _Array
    body_of: _Ints
    padding_m: float
    round_next: _Bools

    def events(self, g1: _Ints, g2: _Ints, near: _Ints) -> _Events:
        if near.size == 0:
            return []
        # Every geometry pair of the two links in one array operation, (g1, g2, 3, samples):
        # one Python step per pair cost more than the arithmetic (issue 23).
        rows = self.world_rows
        all_samples = near.size == rows.shape[2]
        # A link's geometries are consecutive: a slice, then take(), is 4x faster than
        # rows[g][:, :, near], and copies the same numbers.
        a, b = (rows[g[0] : g[-1] + 1] if g[-1] - g[0] == g.size - 1 else rows[g] for g in (g1, g2))
        if not all_samples:
            a, b = a.take(near, axis=2), b.take(near, axis=2)
        diff = a[:, None] - b[None]
        reach = self.radius[g1][:, None] + self.radius[g2][None] + self.padding_m
        close = np.einsum("ghks,ghks->ghs", diff, diff) < (reach * reach)[:, :, None]
        # argwhere is row-major: the events come in the order of the nested loops before.
        return [
            (int(g1[i]), int(g2[j]), near[close[i, j]]) for i, j in np.argwhere(close.any(axis=2))
        ]

    def touching(self, events: _Events, s: int) -> bool:
        return any(
            (ev.size and ev[0] == s) and self.checker.distance(g, h, s) <= CONTACT_TOL_M
            for g, h, ev in events
        )

    def classify(self, events: _Events, always_fraction: float, trials: int) -> str | None:
        """ "Always", "Never" or None (sometimes in collision: keep the pair enabled)."""
        if not events:
            return "Never"
        near = np.zeros(self.q.shape[0], dtype=bool)
        for _, _, ev in events:
            near[ev] = True
        need = math.ceil(always_fraction * trials)
        if near[:trials].sum() >= need:
            # Which events see each of the first samples, as sets: a test per sample and
            # event instead of an array operation.
            seen = [set(ev[: np.searchsorted(ev, trials)].tolist()) for _, _, ev in events]
            distance = self.checker.distance
            touching = free = 0
            for s in np.flatnonzero(near[:trials]).tolist():
                if any(
                    s in sees and distance(g, h, s) <= CONTACT_TOL_M
                    for (g, h, _), sees in zip(events, seen, strict=True)
                ):
                    touching += 1
                else:
                    free += 1
                if touching >= need:
                    return "Always"
                if free > trials - need:
                    break
        for g, h, ev in events:
            if _collides(self, g, h, ev):
                return None
        return "Never"


def _collides(ctx: _Context, g: int, h: int, ev: _Ints) -> bool:
    """True if geometries g (proximal) and h come within the padding at a sample in ``ev``."""
    a, b = int(ctx.body_of[g]), int(ctx.body_of[h])
    c = ctx.checker.objects[h].placement.translation
    # Joint k (a < k <= b) moves h's points by at most rho_k per radian: their distance from
    # joint k's axis, bounded by the chain of offsets from joint k's origin to h's farthest
    # point; for joint b itself, exactly by h's distance from that joint's z axis.
    rho = np.array(
        [
            ctx.offsets[k + 1 : b + 1].sum() + float(np.linalg.norm(c)) + ctx.radius[h]
            for k in range(a + 1, b)
        ]
        + [float(np.hypot(c[0], c[1])) + ctx.radius[h]]
    )
    # A proximal part round about joint a+1's axis does not see that joint turn at all.
    if ctx.round_next[g] and ctx.checker.model.parents[a + 1] == a:
        rho[0] = 0.0
    distance, padding = ctx.checker.distance, ctx.padding_m
    qs = ctx.q[ev, a:b]  # q index k-1 is joint k
    while True:  # the remaining samples are compacted, so that each step does less
        d = distance(g, h, int(ev[0]))
        if d < padding:
            return True
        if ev.size == 1:
            return False
        # Every sample within the certificate of this one is free as well.
        keep = np.abs(qs - qs[0]) @ rho >= d - padding
        keep[0] = False
        qs, ev = qs[keep], ev[keep]
        if not ev.size:
            return False
