"""A cheap reach test, before any IK or collision geometry.

:func:`reach_bounds`: the tool's distance from the first joint's origin (a point no joint
moves) lies in ``[max(0, 2 d_max - sum d), sum d]``, ``d`` the constant distances between
consecutive joint origins and from the last one to the tool (the triangle inequality). A
target outside that band is out of reach, by the band's margin: no IK needed.

:func:`class_out_of_reach`: the same bound for a whole class (see :mod:`design.enumerate`),
so that a class whose arms are all too short is skipped without building one.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
import pinocchio as pin
from numpy.typing import NDArray

from common.model.catalogue import Catalogue, default_catalogue
from design.enumerate import DesignClass

__all__ = ["ReachBand", "class_out_of_reach", "reach_bounds"]

_Array = NDArray[np.float64]


@dataclass(frozen=True)
class ReachBand:
    """The first joint's origin (base frame, m) and the band of tool distances from it (m)."""

    origin_m: _Array
    min_m: float
    max_m: float

    def miss_m(self, target: _Array) -> float:
        """How far outside the band the target lies (0 inside)."""
        r = float(np.linalg.norm(np.asarray(target) - self.origin_m))
        return max(r - self.max_m, self.min_m - r, 0.0)


def reach_bounds(model: pin.Model, tool_frame_id: int) -> ReachBand:
    links = [
        float(np.linalg.norm(model.jointPlacements[j].translation)) for j in range(2, model.njoints)
    ]
    links.append(float(np.linalg.norm(model.frames[tool_frame_id].placement.translation)))
    total = sum(links)
    return ReachBand(
        np.array(model.jointPlacements[1].translation, dtype=float),
        max(0.0, 2 * max(links) - total),
        total,
    )


def class_out_of_reach(
    cls: DesignClass,
    targets_m: Iterable[_Array],
    pivots_deg: Iterable[float],
    catalogue: Catalogue | None = None,
) -> float:
    """A lower bound (m) on how far some target lies beyond every arm of the class; 0 if an
    arm of the class may reach them all.

    For each choice of unit 1 (type and pivot) the first joint's origin ``o1`` is exact; the
    rest of the chain reaches at most ``sum over units 2..n of max(|(x01, z01)| + z12)`` plus
    every link's ``x23`` (unit 1's link comes after its joint too). A class is hopeless when,
    whatever unit 1 is, some target is farther from ``o1`` than that.
    """
    cat = catalogue or default_catalogue()
    types = cat.unit_types.values()
    hop = max(math.hypot(t.x01_m, t.z01_m) + t.z12_m for t in types)
    longest_link = max((t.x23_m for t in types if t.link is not None), default=0.0)
    rest = hop * (len(cls.kinds) - 1) + longest_link * cls.links
    points = [np.asarray(t, dtype=float) for t in targets_m]
    best = math.inf
    for t, pivot in itertools.product(types, pivots_deg):
        p = math.radians(pivot)
        o1 = np.array([t.x01_m + t.z12_m * math.sin(p), 0.0, t.z01_m + t.z12_m * math.cos(p)])
        worst = max((float(np.linalg.norm(x - o1)) - rest for x in points), default=0.0)
        best = min(best, max(worst, 0.0))
    return best
