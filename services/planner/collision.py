"""Collision checking of states and of motions, with pinocchio and coal.

The arm's collision geometry (from the URDF) and the scene's obstacles go into one
``pin.GeometryModel``. Checked pairs: every robot-robot pair except those within one rigid
body and the model's disabled pairs (SRDF), and every robot-obstacle pair.

The measure is a *clearance*: the smallest distance over the checked pairs minus that pair's
padding (``padding_m`` to obstacles, ``self_padding_m`` between links). A state is valid when
its clearance is positive. To make that cheap, numpy first bounds every pair's distance from
below at once (a bounding sphere per robot geometry for self pairs; a few spheres along each
long geometry against the exact obstacle shapes), then coal computes exact distances in the
order of those bounds for the pairs whose bound is small (``REFINE_BELOW_M``): the
clearance is exact where it matters (near contact) and a cheap lower bound elsewhere.

Motions are checked by conservative advancement along the straight joint-space segment.
``reach_m[j]`` bounds the distance from joint j's axis to any point it moves, so a joint
step ``dq`` moves no point of the arm, relative to any other part or to the scene, more than
``sum(|dq| * reach_m)``. From a state with clearance ``c`` the check steps that far by
``max(c, resolution_m)``. So every checked state has a positive clearance and no point moves
more than ``resolution_m`` between checks where the clearance is small: along the whole
motion, the true distance stays above ``padding - resolution_m`` (zero or more at the
defaults). Far from obstacles the steps are long, so a free motion costs a few checks.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass

import coal
import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike, NDArray

from common.messages import Scene
from common.scene import obstacle_geometry
from services.planner.model import PlanningModel

__all__ = ["REFINE_BELOW_M", "CollisionChecker", "CollisionOptions"]

#: clearances below this are computed exactly with coal; above it, numpy's bound is used
REFINE_BELOW_M = 0.01
_Array = NDArray[np.float64]


@dataclass(frozen=True)
class CollisionOptions:
    """Paddings and motion resolution, metres. ``resolution_m`` is capped by the paddings."""

    padding_m: float = 0.01
    self_padding_m: float = 0.005
    resolution_m: float = 0.005

    def __post_init__(self) -> None:
        for name in ("padding_m", "self_padding_m", "resolution_m"):
            value = getattr(self, name)
            if not isinstance(value, int | float) or not math.isfinite(value) or value < 0:
                raise ValueError(f"{name} must be a finite number >= 0 (metres), got {value!r}")
        if self.resolution_m <= 0:
            raise ValueError(f"resolution_m must be > 0 (metres), got {self.resolution_m!r}")

    @property
    def step_m(self) -> float:
        """The resolution actually used: at most the smaller padding, at least 1 mm."""
        return max(min(self.resolution_m, self.padding_m, self.self_padding_m), 1e-3)


def _spheres(shape: coal.CollisionGeometry, split: bool = True) -> list[tuple[_Array, float]]:
    """Bounding spheres (centre in the shape frame, radius) covering a shape.

    With ``split`` a long box or cylinder gets several, one per near-cubic piece.
    """
    if isinstance(shape, coal.Sphere):
        return [(np.zeros(3), float(shape.radius))]
    if isinstance(shape, coal.Box):
        half = np.array(shape.halfSide, dtype=float)
        axis = int(np.argmax(half))
    elif isinstance(shape, coal.Cylinder):
        # A cylinder's cross-section is round: cut it along z only, into discs.
        half = np.array([shape.radius, shape.radius, shape.halfLength], dtype=float)
        axis = 2
    else:  # meshes and other shapes: one sphere around the local AABB
        shape.computeLocalAABB()
        low, high = np.array(shape.aabb_local.min_), np.array(shape.aabb_local.max_)
        return [((low + high) / 2, float(np.linalg.norm(high - low) / 2))]
    # Cut a long shape along its axis into near-cubic pieces, one sphere around each.
    widest_other = float(np.delete(half, axis).max())
    pieces = max(1, math.ceil(half[axis] / max(widest_other, 1e-3))) if split else 1
    piece = half.copy()
    piece[axis] = half[axis] / pieces
    if isinstance(shape, coal.Cylinder):
        radius = math.hypot(float(shape.radius), float(piece[2]))
    else:
        radius = float(np.linalg.norm(piece))
    out = []
    for k in range(pieces):
        centre = np.zeros(3)
        centre[axis] = -half[axis] + (2 * k + 1) * piece[axis]
        out.append((centre, radius))
    return out


class CollisionChecker:
    """State and motion checks of one model in one scene (not thread-safe: one per thread)."""

    def __init__(
        self, pm: PlanningModel, scene: Scene | None = None, options: CollisionOptions | None = None
    ) -> None:
        self.pm = pm
        self.options = options or CollisionOptions()
        self.model = pm.model
        self.data = pm.model.createData()
        self.geom = pin.GeometryModel(pm.collision_model)
        n_robot = int(self.geom.ngeoms)
        self.obstacle_names: list[str] = []
        for obstacle in scene.obstacles if scene is not None else ():
            shape, placement = obstacle_geometry(obstacle)
            self.geom.addGeometryObject(
                pin.GeometryObject(f"scene/{obstacle.name}", 0, 0, placement, shape)
            )
            self.obstacle_names.append(obstacle.name)
        self._n_robot = n_robot
        self._build_pairs()
        self.gdata = pin.GeometryData(self.geom)
        self._build_spheres()
        self.reach_m = self._reach()

    # -- set-up ---------------------------------------------------------------------------
    def _build_pairs(self) -> None:
        geoms = self.geom.geometryObjects
        link = [str(self.model.frames[g.parentFrame].name) for g in geoms]
        self_pairs, obstacle_pairs = [], []
        for a in range(self._n_robot):
            for b in range(a + 1, self._n_robot):
                if geoms[a].parentJoint == geoms[b].parentJoint:
                    continue  # one rigid body: the distance never changes
                if tuple(sorted((link[a], link[b]))) in self.pm.disabled_pairs:
                    continue
                self_pairs.append((a, b))
            for o in range(self._n_robot, int(self.geom.ngeoms)):
                obstacle_pairs.append((a, o))
        for a, b in self_pairs + obstacle_pairs:
            self.geom.addCollisionPair(pin.CollisionPair(a, b))
        self._self_pairs = np.array(self_pairs, dtype=int).reshape(-1, 2)
        self._obstacle_pairs = np.array(obstacle_pairs, dtype=int).reshape(-1, 2)
        self._n_self = len(self_pairs)
        self._pair_names = [f"{geoms[a].name} - {geoms[b].name}" for a, b in self_pairs]
        self._pair_names += [f"{geoms[a].name} - {geoms[b].name}" for a, b in obstacle_pairs]

    def _build_spheres(self) -> None:
        centres, radii, owner, joints = [], [], [], []
        for g in range(self._n_robot):
            obj = self.geom.geometryObjects[g]
            for centre, radius in _spheres(obj.geometry):
                centres.append(obj.placement.act(centre))  # in the parent joint's frame
                radii.append(radius)
                owner.append(g)
                joints.append(obj.parentJoint)
        self._sc = np.array(centres)
        self._sr = np.array(radii)
        self._sj = np.array(joints, dtype=int)
        owner_arr = np.array(owner, dtype=int)
        self._sphere_start = np.searchsorted(owner_arr, np.arange(self._n_robot))
        # Self pairs are bounded with one sphere per geometry: they are many, and the exact
        # pass below prunes by the bound, so a looser bound costs little.
        self._gc = np.zeros((self._n_robot, 3))
        self._gr = np.zeros(self._n_robot)
        self._gj = np.zeros(self._n_robot, dtype=int)
        for g in range(self._n_robot):
            obj = self.geom.geometryObjects[g]
            (centre, radius), = _spheres(obj.geometry, split=False)
            self._gc[g], self._gr[g], self._gj[g] = obj.placement.act(centre), radius, obj.parentJoint
        self._self_radii = self._gr[self._self_pairs[:, 0]] + self._gr[self._self_pairs[:, 1]]
        # Obstacles by shape, as arrays: rotation (world from obstacle), centre, size terms.
        self._boxes, self._cylinders, self._balls = [], [], []
        for o in range(self._n_robot, int(self.geom.ngeoms)):
            obj = self.geom.geometryObjects[o]
            shape, m = obj.geometry, obj.placement
            if isinstance(shape, coal.Box):
                self._boxes.append((o, m.rotation, m.translation, np.array(shape.halfSide)))
            elif isinstance(shape, coal.Cylinder):
                size = np.array([shape.radius, shape.halfLength])
                self._cylinders.append((o, m.rotation, m.translation, size))
            else:
                self._balls.append((o, m.rotation, m.translation, np.array([shape.radius])))
        self._obstacle_order = [o for group in (self._boxes, self._cylinders, self._balls)
                                for o, *_ in group]
        self._shape_arrays = [
            (np.array([r for _, r, _, _ in g]), np.array([t for _, _, t, _ in g]),
             np.array([s for _, _, _, s in g]))
            if g else None
            for g in (self._boxes, self._cylinders, self._balls)
        ]
        # (geometry, obstacle) -> collision pair index, as a matrix.
        n_obs = int(self.geom.ngeoms) - self._n_robot
        order = {o: k for k, o in enumerate(self._obstacle_order)}
        self._obstacle_pair_index = np.zeros((self._n_robot, n_obs), dtype=int)
        for k, (a, o) in enumerate(self._obstacle_pairs):
            self._obstacle_pair_index[a, order[o]] = self._n_self + k
        # The margin vector of _lower_bounds: self pairs, then (geometry, obstacle) row-major.
        self._margin_pair = np.concatenate(
            [np.arange(self._n_self), self._obstacle_pair_index.ravel()]
        ).astype(int)
        n_obstacle_pairs = self._margin_pair.size - self._n_self
        self._margin_padding = np.concatenate(
            [np.full(self._n_self, self.options.self_padding_m),
             np.full(n_obstacle_pairs, self.options.padding_m)]
        )
        self._margin_name = [self._pair_names[int(i)] for i in self._margin_pair]

    def _reach(self) -> _Array:
        """``reach_m[i]``: bound on the distance from joint i+1's origin to what it moves."""
        model = self.model
        offset = [float(np.linalg.norm(model.jointPlacements[j].translation))
                  for j in range(model.njoints)]
        sphere_far = np.linalg.norm(self._sc, axis=1) + self._sr
        far_on_joint = np.zeros(model.njoints)
        for j in range(model.njoints):
            on = sphere_far[self._sj == j]
            far_on_joint[j] = on.max() if on.size else 0.0
        tool = model.frames[self.pm.tool_frame_id]
        far_on_joint[tool.parentJoint] = max(
            far_on_joint[tool.parentJoint], float(np.linalg.norm(tool.placement.translation))
        )
        reach = np.zeros(model.nq)
        for j in range(1, model.njoints):
            best = 0.0
            for k in range(j, model.njoints):  # a serial chain: joint k moves with joint j
                if not self._is_descendant(k, j):
                    continue
                chain = sum(offset[m] for m in self._path(j, k))
                best = max(best, chain + far_on_joint[k])
            reach[model.joints[j].idx_q] = best
        return reach

    def _is_descendant(self, k: int, j: int) -> bool:
        while k > j:
            k = self.model.parents[k]
        return k == j

    def _path(self, j: int, k: int) -> Iterable[int]:
        """Joints after j up to k (whose placements chain j's origin to k's)."""
        out = []
        while k != j:
            out.append(k)
            k = self.model.parents[k]
        return out

    # -- states ---------------------------------------------------------------------------
    def _lower_bounds(self, q: _Array) -> _Array:
        """Lower bounds of every checked pair's margin (distance minus padding), metres."""
        pin.forwardKinematics(self.model, self.data, q)
        oMi = np.array([m.homogeneous for m in self.data.oMi])
        gH = np.take(oMi, self._gj, axis=0)
        gc = np.einsum("sij,sj->si", gH[:, :3, :3], self._gc) + gH[:, :3, 3]
        gap = np.take(gc, self._self_pairs[:, 0], axis=0) - np.take(gc, self._self_pairs[:, 1], axis=0)
        self_lb = np.sqrt(np.einsum("ij,ij->i", gap, gap)) - self._self_radii
        if not self._obstacle_order:
            return self_lb - self.options.self_padding_m
        sH = np.take(oMi, self._sj, axis=0)
        centres = np.einsum("sij,sj->si", sH[:, :3, :3], self._sc) + sH[:, :3, 3]
        parts = []
        for kind, arrays in enumerate(self._shape_arrays):
            if arrays is None:
                continue
            rot, trans, size = arrays
            # Sphere centres in each obstacle's frame: (obstacles, spheres, 3).
            local = np.matmul(centres[None, :, :] - trans[:, None, :], rot)
            if kind == 0:
                outside = np.maximum(np.abs(local) - size[:, None, :], 0.0)
                dist = np.sqrt(np.einsum("osi,osi->os", outside, outside))
            elif kind == 1:
                radial = np.sqrt(np.einsum("osi,osi->os", local[..., :2], local[..., :2]))
                radial = np.maximum(radial - size[:, None, 0], 0.0)
                axial = np.maximum(np.abs(local[..., 2]) - size[:, None, 1], 0.0)
                dist = np.hypot(radial, axial)
            else:
                dist = np.sqrt(np.einsum("osi,osi->os", local, local)) - size[:, None, 0]
            parts.append(dist)
        per_sphere = np.concatenate(parts, axis=0).T - self._sr[:, None]
        obstacle_lb = np.minimum.reduceat(per_sphere, self._sphere_start, axis=0)
        return np.concatenate(
            [self_lb - self.options.self_padding_m, obstacle_lb.ravel() - self.options.padding_m]
        )

    def _exact_margin(self, k: int) -> float:
        d = pin.computeDistance(self.geom, self.gdata, int(self._margin_pair[k])).min_distance
        return float(d) - float(self._margin_padding[k])

    def clearance(self, q: ArrayLike, *, exact_below_m: float = REFINE_BELOW_M) -> float:
        """A lower bound of the clearance at ``q``: the smallest pair distance minus padding.

        It is exact wherever the clearance is below ``exact_below_m`` (in particular its
        sign is always right): pairs whose numpy bound is under that get coal's exact
        distance, the others keep their bound. Positive means collision-free.
        """
        bounds = self._lower_bounds(np.asarray(q, dtype=float))
        close = np.flatnonzero(bounds < exact_below_m)
        if close.size:
            pin.updateGeometryPlacements(self.model, self.data, self.geom, self.gdata)
            for k in close[np.argsort(bounds[close])]:
                bounds[k] = self._exact_margin(int(k))
                if bounds[k] <= 0.0:
                    return float(bounds[k])
        return float(bounds.min()) if bounds.size else math.inf

    def is_valid(self, q: ArrayLike) -> bool:
        """Within the joint limits and collision-free (with padding)."""
        qa = np.asarray(q, dtype=float)
        return self.pm.limits.within(qa) and self.clearance(qa, exact_below_m=0.0) > 0.0

    def contacts(self, q: ArrayLike) -> list[str]:
        """Pairs closer than their padding at ``q``, for error messages (exact, slow)."""
        pin.forwardKinematics(self.model, self.data, np.asarray(q, dtype=float))
        pin.updateGeometryPlacements(self.model, self.data, self.geom, self.gdata)
        out = []
        for k in range(len(self._margin_pair)):
            margin = self._exact_margin(k)
            if margin <= 0.0:
                pad = self._margin_padding[k]
                out.append(
                    f"{self._margin_name[k]} ({(margin + pad) * 1000:.1f} mm apart, padding "
                    f"{pad * 1000:.0f} mm)"
                )
        return out

    # -- motions --------------------------------------------------------------------------
    def displacement_bound(self, dq: ArrayLike) -> float:
        """Bound on how far any point of the arm moves for a joint step ``dq``, metres."""
        return float(np.abs(np.asarray(dq, dtype=float)) @ self.reach_m)

    def motion_valid(self, q1: ArrayLike, q2: ArrayLike, *, check_start: bool = True) -> bool:
        """Whether the straight joint-space motion q1 -> q2 is valid throughout."""
        a, b = np.asarray(q1, dtype=float), np.asarray(q2, dtype=float)
        limits = self.pm.limits
        if not (limits.within(a) and limits.within(b)):
            return False  # the box of limits is convex: the segment stays inside
        if self.clearance(b) <= 0.0:
            return False
        length = self.displacement_bound(b - a)
        s = 0.0
        if not check_start:
            # The caller vouches for q1; take the first step from the resolution alone.
            s = self.options.step_m / length if length > 0 else 1.0
        step_m = self.options.step_m
        while s < 1.0:
            c = self.clearance(a + s * (b - a))
            if c <= 0.0:
                return False
            s += max(c, step_m) / length if length > 0 else 1.0
        return True

    def path_valid(self, waypoints: ArrayLike) -> bool:
        points = np.asarray(waypoints, dtype=float)
        if not self.is_valid(points[0]):
            return False
        return all(
            self.motion_valid(points[i], points[i + 1], check_start=False)
            for i in range(len(points) - 1)
        )
