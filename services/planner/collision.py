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

The set-up (that geometry model, the checked pairs, their spheres as the compiled bounds'
arrays, each joint's ``reach_m``) is built once, by the base class
:class:`services.planner.collision_setup.CollisionSetup`; this module holds the queries.
"""

from __future__ import annotations

import copy
import dataclasses
import math

import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike, NDArray

from services.planner.bounds import margin_bounds
from services.planner.certify import (
    EXACT,
    NEED_EXACT,
    QUEUE_FULL,
    VALID,
    certify,
    coarse_states,
    queue_rows,
)
from services.planner.collision_setup import CollisionOptions, CollisionSetup

__all__ = ["REFINE_BELOW_M", "TIGHT_BELOW_M", "CollisionChecker", "CollisionOptions"]

#: clearances below this are computed exactly with coal; above it, the compiled bound is used
REFINE_BELOW_M = 0.0
#: margins below this get the tightest bounds (split spheres, then separating axes); the
#: pairs above it keep the first, coarser bound that clears it
TIGHT_BELOW_M = 0.03
#: first sampling of a motion: one state per this much displacement bound, metres
COARSE_STEP_M = 0.04
_Array = NDArray[np.float64]


class CollisionChecker(CollisionSetup):
    """State and motion checks of one model in one scene (not thread-safe: one per thread)."""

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
