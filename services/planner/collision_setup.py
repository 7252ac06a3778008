"""What the collision checker checks, built once per model and scene: geometry, pairs, arrays.

:class:`CollisionSetup` puts the arm's collision geometry and the scene's obstacles into one
``pin.GeometryModel``, picks the checked pairs (robot-robot except within one rigid body and
the SRDF's disabled pairs; every robot-obstacle pair), bounds every geometry by spheres,
lays all of it out as the arrays the compiled bounds read (:mod:`services.planner.bounds`),
and bounds how far each joint moves the points after it (``reach_m``, for the certified
motion checks). :class:`services.planner.collision.CollisionChecker` extends it with the
state and motion queries. The two are apart because this half runs once, when a checker is
made, and never again: the queries, which run hundreds of times a plan, read only its
arrays. :class:`CollisionOptions` (the paddings) is here because the set-up already needs
them; :mod:`services.planner.collision` re-exports it.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass

import coal
import numpy as np
import pinocchio as pin
from numpy.typing import NDArray

from common.fabric.messages import Scene
from common.model.scene import obstacle_geometry
from services.planner.bounds import body_spheres, joint_arrays, shape_arrays
from services.planner.model import PlanningModel
from services.planner.spheres import bounding_spheres

__all__ = ["CollisionOptions", "CollisionSetup"]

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


class CollisionSetup:
    """The checked geometry of one model in one scene, as arrays (see the module docstring)."""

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
            for centre, radius in bounding_spheres(obj.geometry):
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
            ((centre, radius),) = bounding_spheres(obj.geometry, split=False)
            self._gc[g], self._gr[g], self._gj[g] = (
                obj.placement.act(centre),
                radius,
                obj.parentJoint,
            )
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
        self._obstacle_order = [
            o for group in (self._boxes, self._cylinders, self._balls) for o, *_ in group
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
            [
                np.full(self._n_self, self.options.self_padding_m),
                np.full(n_obstacle_pairs, self.options.padding_m),
            ]
        )
        self._margin_name = [self._pair_names[int(i)] for i in self._margin_pair]
        # The same, as the compiled bounds' arrays (services.planner.bounds).
        ja = joint_arrays(self.model)
        self._joints = (ja.parents, ja.idx_q, ja.rotation, ja.translation, ja.axis, ja.kind)
        self._geometries = (
            self._gj.astype(np.int64),
            self._gc,
            self._gr,
            self._self_pairs.astype(np.int64),
        )
        starts = np.append(self._sphere_start, len(self._sr)).astype(np.int64)
        self._spheres = (self._sj.astype(np.int64), self._sc.reshape(-1, 3), self._sr, starts)
        self._shapes = shape_arrays([self.geom.geometryObjects[g] for g in range(self._n_robot)])
        self._bodies = body_spheres(self._gj, self._gc, self._gr, self.model.njoints)
        kinds = [0] * len(self._boxes) + [1] * len(self._cylinders) + [2] * len(self._balls)
        groups = self._boxes + self._cylinders + self._balls
        sizes = np.zeros((len(groups), 3))
        for i, (_, _, _, size) in enumerate(groups):
            sizes[i, : size.size] = size
        self._obstacles = (
            np.array(kinds, dtype=np.int64),
            np.array([r for _, r, _, _ in groups]).reshape(-1, 3, 3),
            np.array([t for _, _, t, _ in groups]).reshape(-1, 3),
            sizes,
        )
        # Everything the compiled bounds read, in the order margin_bounds unpacks it.
        self._arrays = (
            self._joints, self._geometries, self._shapes, self._spheres, self._bodies,
            self._obstacles,
        )  # fmt: skip

    def _reach(self) -> _Array:
        """``reach_m[i]``: bound on the distance from joint i+1's origin to what it moves."""
        model = self.model
        offset = [
            float(np.linalg.norm(model.jointPlacements[j].translation))
            for j in range(model.njoints)
        ]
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
