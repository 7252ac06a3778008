"""Collision checking of states and of motions, with pinocchio and coal.

The arm's collision geometry (from the URDF) and the scene's obstacles go into one
``pin.GeometryModel``. Checked pairs: every robot-robot pair except those within one rigid
body and the model's disabled pairs (SRDF), and every robot-obstacle pair.

The measure is a *clearance*: the smallest distance over the checked pairs minus that pair's
padding (``padding_m`` to obstacles, ``self_padding_m`` between links). A state is valid when
its clearance is positive. To make that cheap, every geometry is covered by a few bounding
spheres, and numpy gives a lower bound of every pair's distance at once; coal computes the
exact distance only for pairs whose bound is within ``EXACT_BAND_M`` of their padding.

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

__all__ = ["EXACT_BAND_M", "CollisionChecker", "CollisionOptions"]

#: pairs whose lower bound is within this of their padding get an exact coal distance
EXACT_BAND_M = 0.03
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


def _spheres(shape: coal.CollisionGeometry) -> list[tuple[_Array, float]]:
    """Bounding spheres (centre in the shape frame, radius) covering a shape."""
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
    pieces = max(1, math.ceil(half[axis] / max(widest_other, 1e-3)))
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
    def _sphere_centres(self, q: _Array) -> _Array:
        pin.forwardKinematics(self.model, self.data, q)
        rot = np.array([m.rotation for m in self.data.oMi])
        pos = np.array([m.translation for m in self.data.oMi])
        return np.einsum("kij,kj->ki", rot[self._sj], self._sc) + pos[self._sj]

    def _obstacle_bounds(self, centres: _Array) -> _Array:
        """(robot geometry, obstacle) lower bounds of the distance, obstacle order as built."""
        parts = []
        for kind, arrays in enumerate(self._shape_arrays):
            if arrays is None:
                continue
            rot, trans, size = arrays
            # Sphere centres in each obstacle's frame: (spheres, obstacles, 3).
            local = np.einsum("oji,soj->soi", rot, centres[:, None, :] - trans[None, :, :])
            if kind == 0:
                outside = np.maximum(np.abs(local) - size[None, :, :], 0.0)
                dist = np.linalg.norm(outside, axis=2)
            elif kind == 1:
                radial = np.maximum(np.linalg.norm(local[..., :2], axis=2) - size[None, :, 0], 0)
                axial = np.maximum(np.abs(local[..., 2]) - size[None, :, 1], 0.0)
                dist = np.hypot(radial, axial)
            else:
                dist = np.maximum(np.linalg.norm(local, axis=2) - size[None, :, 0], 0.0)
            parts.append(dist - self._sr[:, None])
        per_sphere = np.concatenate(parts, axis=1)
        return np.minimum.reduceat(per_sphere, self._sphere_start, axis=0)

    def _pair_bounds(self, centres: _Array) -> tuple[_Array, _Array]:
        """Lower bounds of self-pair distances, and of (geometry, obstacle) distances."""
        if self._n_self:
            gap = np.linalg.norm(centres[self._sa] - centres[self._sb], axis=1)
            gap -= self._sr[self._sa] + self._sr[self._sb]
            self_lb = np.minimum.reduceat(gap, self._self_starts)
        else:
            self_lb = np.zeros(0)
        obstacle_lb = (
            self._obstacle_bounds(centres) if self._obstacle_order else np.zeros((self._n_robot, 0))
        )
        return self_lb, obstacle_lb

    def _exact(self, pair_indices: _Array) -> _Array:
        pin.updateGeometryPlacements(self.model, self.data, self.geom, self.gdata)
        return np.array(
            [pin.computeDistance(self.geom, self.gdata, int(i)).min_distance for i in pair_indices]
        )

    def clearance(self, q: ArrayLike) -> float:
        """Smallest pair distance minus its padding, metres; positive means collision-free."""
        qa = np.asarray(q, dtype=float)
        opt = self.options
        self_lb, obstacle_lb = self._pair_bounds(self._sphere_centres(qa))
        self_margin = self_lb - opt.self_padding_m
        obs_margin = obstacle_lb - opt.padding_m
        close_self = np.flatnonzero(self_margin < EXACT_BAND_M)
        close_obs = np.argwhere(obs_margin < EXACT_BAND_M)
        if close_self.size or close_obs.size:
            pairs = np.concatenate([close_self, self._obstacle_pair_index[tuple(close_obs.T)]])
            exact = self._exact(pairs)
            self_margin[close_self] = exact[: close_self.size] - opt.self_padding_m
            obs_margin[tuple(close_obs.T)] = exact[close_self.size :] - opt.padding_m
        best = math.inf
        if self_margin.size:
            best = float(self_margin.min())
        if obs_margin.size:
            best = min(best, float(obs_margin.min()))
        return best

    def is_valid(self, q: ArrayLike) -> bool:
        """Within the joint limits and collision-free (with padding)."""
        qa = np.asarray(q, dtype=float)
        return self.pm.limits.within(qa) and self.clearance(qa) > 0.0

    def contacts(self, q: ArrayLike) -> list[str]:
        """Names of the pairs closer than their padding, for error messages (exact, slow)."""
        qa = np.asarray(q, dtype=float)
        pin.forwardKinematics(self.model, self.data, qa)
        out = []
        distances = self._exact(np.arange(len(self._pair_names)))
        for i, d in enumerate(distances):
            padding = self.options.self_padding_m if i < self._n_self else self.options.padding_m
            if d <= padding:
                out.append(f"{self._pair_names[i]} ({d * 1000:.1f} mm, padding "
                           f"{padding * 1000:.0f} mm)")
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
