"""Collision checking of states and of motions, with pinocchio and coal.

The arm's collision geometry (from the URDF) and the scene's obstacles go into one
``pin.GeometryModel``. Checked pairs: every robot-robot pair except those within one rigid
body and the model's disabled pairs (SRDF), and every robot-obstacle pair.

The measure is a *clearance*: the smallest distance over the checked pairs minus that pair's
padding (``padding_m`` to obstacles, ``self_padding_m`` between links). A state is valid when
its clearance is positive. To make that cheap, a compiled pass (:mod:`services.planner.bounds`)
first bounds every pair's distance from below, coarse to fine as far as the pair is near:
a sphere around each joint's parts, one around each part, a few along each long part, then
the gap along the best of a few separating axes (exact when faces or edges face each other,
within a few millimetres in most near contacts). Coal computes exact distances only where
a bound says a pair may be inside its padding (``REFINE_BELOW_M``, 0): the clearance's sign
is always right, and the value a tight lower bound. (With the bisection compiled, an extra
level of it costs less than a coal call: refining bounds above 0 as well, as before, cost
10-20 % more CPU per plan, measured in the farm cell.)

Motions are checked by certified bisection. ``reach_m[j]`` bounds the distance from joint
j's axis to any point it moves, so a joint step ``dq`` moves no point of the arm, relative
to any other part or to the scene, more than ``x = sum(|dq| * reach_m)``. Parametrize the
motion by that bound; between two checked states with margins ``c0, c1 > 0`` and ``x1 - x0
<= c0 + c1`` no pair can have closed its gap, so the interval is free; longer intervals are
halved, down to ``step_m`` (``resolution_m``, capped by the paddings). Hence along the whole
motion the true distance stays above ``padding - step_m / 2``, and far from obstacles a
motion costs a few states. The bisection runs compiled, bounds included
(:mod:`services.planner.certify`, :mod:`services.planner.bounds`); it returns to Python only
for coal's exact distances.
"""

from __future__ import annotations

import copy
import dataclasses
import math
from collections.abc import Iterable
from dataclasses import dataclass

import coal
import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike, NDArray

from common.fabric.messages import Scene
from common.model.scene import obstacle_geometry
from services.planner.bounds import body_spheres, joint_arrays, margin_bounds, shape_arrays
from services.planner.certify import (
    EXACT,
    NEED_EXACT,
    QUEUE_FULL,
    VALID,
    certify,
    coarse_states,
    queue_rows,
)
from services.planner.model import PlanningModel
from services.planner.spheres import bounding_spheres

__all__ = ["REFINE_BELOW_M", "TIGHT_BELOW_M", "CollisionChecker", "CollisionOptions"]

#: clearances below this are computed exactly with coal; above it, the compiled bound is used
REFINE_BELOW_M = 0.0
#: margins below this get the tightest bounds (split spheres, then separating axes); the
#: pairs above it keep the first, coarser bound that clears it
TIGHT_BELOW_M = 0.03
#: first sampling of a motion: one state per this much displacement bound, metres
COARSE_STEP_M = 0.04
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

    # -- states ---------------------------------------------------------------------------
    def _bounds(self, q: _Array) -> _Array:
        """Lower bounds (N, pairs) of every checked pair's margin (distance minus padding) at
        the states ``q`` (N, nq): compiled (:mod:`services.planner.bounds`)."""
        out = np.empty((len(q), self._margin_pair.size))
        margin_bounds(
            np.ascontiguousarray(q, dtype=float), self._arrays, self._margin_padding,
            TIGHT_BELOW_M, out,
        )  # fmt: skip
        return out

    def _lower_bounds(self, q: _Array) -> _Array:
        """Margin lower bounds at one state."""
        return self._bounds(np.asarray(q, dtype=float).reshape(1, -1))[0]

    def _exact_margin(self, k: int) -> float:
        d = pin.computeDistance(self.geom, self.gdata, int(self._margin_pair[k])).min_distance
        return float(d) - float(self._margin_padding[k])

    def _refine(self, q: _Array, bounds: _Array, exact_below_m: float) -> float:
        """Replace small bounds by coal's exact margins (FK at ``q``); the clearance."""
        close = np.flatnonzero(bounds < exact_below_m)
        if close.size:
            # One binding call (FK inside) instead of two: this runs hundreds of times a plan.
            pin.updateGeometryPlacements(self.model, self.data, self.geom, self.gdata, q)
            for k in close[np.argsort(bounds[close])]:
                bounds[k] = self._exact_margin(int(k))
                if bounds[k] <= 0.0:
                    return float(bounds[k])
        return float(bounds.min()) if bounds.size else math.inf

    def clearance(self, q: ArrayLike, *, exact_below_m: float = REFINE_BELOW_M) -> float:
        """A lower bound of the clearance at ``q``: the smallest pair distance minus padding.

        It is exact wherever the clearance is below ``exact_below_m`` (in particular its
        sign is always right): pairs whose numpy bound is under that get coal's exact
        distance, the others keep their bound. Positive means collision-free.
        """
        qa = np.asarray(q, dtype=float)
        return self._refine(qa, self._lower_bounds(qa), exact_below_m)

    def clearances(self, qs: ArrayLike) -> _Array:
        """Clearance lower bounds of many states (N, nq) at once, one vectorized pass.

        Exact below ``REFINE_BELOW_M`` (so exact in sign), a bound above it.
        """
        q = np.asarray(qs, dtype=float).reshape(-1, self.model.nq)
        bounds = self._bounds(q)
        out = bounds.min(axis=1) if bounds.shape[1] else np.full(len(q), math.inf)
        for i in np.flatnonzero(out < REFINE_BELOW_M):
            out[i] = self._refine(q[i], bounds[i], REFINE_BELOW_M)
        return out

    def is_valid(self, q: ArrayLike) -> bool:
        """Within the joint limits and collision-free (with padding)."""
        qa = np.asarray(q, dtype=float)
        return self.pm.limits.within(qa) and self.clearance(qa, exact_below_m=0.0) > 0.0

    def near(self, q: ArrayLike) -> list[tuple[int, float]]:
        """``(pair, exact distance m)`` of the pairs closer than their padding at ``q``, nearest
        first (coal for the pairs whose lower bound is not positive: for starts and errors)."""
        qa = np.asarray(q, dtype=float)
        candidates = np.flatnonzero(self._lower_bounds(qa) <= 0.0)
        pin.forwardKinematics(self.model, self.data, qa)
        pin.updateGeometryPlacements(self.model, self.data, self.geom, self.gdata)
        out = []
        for k in candidates.tolist():
            margin = self._exact_margin(k)
            if margin <= 0.0:
                out.append((k, margin + float(self._margin_padding[k])))
        return sorted(out, key=lambda item: item[1])

    def pair_name(self, pair: int) -> str:
        """``j3_casing_out_0 - scene/tray``: the two geometries of a pair (by index)."""
        return self._margin_name[pair]

    def describe(self, pair: int, distance_m: float) -> str:
        """``j3_casing_out_0 - scene/tray (4.1 mm apart, padding 10 mm)``."""
        what = "apart" if distance_m > 0 else "deep, in contact"
        return (
            f"{self._margin_name[pair]} ({abs(distance_m) * 1000:.1f} mm {what}, padding "
            f"{self._margin_padding[pair] * 1000:.0f} mm)"
        )

    def contacts(self, q: ArrayLike) -> list[str]:
        """Pairs closer than their padding at ``q``, for error messages (exact, slow)."""
        return [self.describe(k, d) for k, d in self.near(q)]

    def relaxed(self, paddings: dict[int, float], resolution_m: float) -> CollisionChecker:
        """This checker with the paddings of some pairs (by index) replaced, and a finer motion
        resolution: for a motion out of the padding. Shares this checker's data (one thread)."""
        other = copy.copy(self)
        other._margin_padding = self._margin_padding.copy()
        for k, padding in paddings.items():
            other._margin_padding[k] = padding
        other.options = dataclasses.replace(self.options, resolution_m=resolution_m)
        return other

    # -- motions --------------------------------------------------------------------------
    def polyline_valid(self, vertices: ArrayLike) -> bool:
        """Whether the joint-space polyline through ``vertices`` is collision-free throughout:
        the certified bisection of the module docstring, compiled
        (:mod:`services.planner.certify`), back here only for coal's exact distances."""
        # C order: the compiled kernel has one signature, loaded once (no compiling later).
        points = np.ascontiguousarray(vertices, dtype=float)
        limits = self.pm.limits
        if not limits.within_all(points):
            return False  # the box of limits is convex: the polyline stays inside
        travelled = np.concatenate(
            [[0.0], np.cumsum(np.abs(np.diff(points, axis=0)) @ self.reach_m)]
        )
        length = float(travelled[-1])
        if length <= 0.0:
            return bool(self.clearances(points[:1])[0] > 0.0)
        step_m = self.options.step_m
        # Coarse first: most motions that fail do so at one of a few evenly spread states.
        fractions, order = coarse_states(min(max(2, math.ceil(length / COARSE_STEP_M) + 1), 17))
        xs = length * fractions
        queue = np.empty((queue_rows(length, step_m, xs.size), 4))
        coarse_c = np.empty(xs.size)
        istate = np.zeros(5, dtype=np.int64)
        fstate = np.zeros(5)
        q_out = np.empty(points.shape[1])
        row_out = np.empty(self._margin_pair.size)
        while True:
            status = certify(
                points, travelled, step_m, xs, order, coarse_c, self._arrays,
                self._margin_padding, TIGHT_BELOW_M, REFINE_BELOW_M, queue, istate, fstate,
                q_out, row_out,
            )  # fmt: skip
            if status != NEED_EXACT:
                if status == QUEUE_FULL:
                    raise RuntimeError(f"certified bisection: queue of {len(queue)} too small")
                return status == VALID
            # Coal's exact distances for the pairs near contact; then the kernel goes on.
            clearance = self._refine(q_out, row_out, REFINE_BELOW_M)
            if clearance <= 0.0:
                return False
            fstate[EXACT] = clearance

    def motion_valid(self, q1: ArrayLike, q2: ArrayLike) -> bool:
        """Whether the straight joint-space motion q1 -> q2 is valid throughout."""
        return self.polyline_valid(np.array([q1, q2], dtype=float))
