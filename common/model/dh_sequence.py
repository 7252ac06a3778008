"""DH table -> modular sequence (paper section 4.2), sequence -> DH, and the fidelity report.

The paper's rules decide the structure, row by row (row ``i`` links joint ``i`` to joint
``i+1``; the last row links the last joint to the tool):

1. ``a != 0``: unit ``i`` carries a link module (unit type 3 or 4);
2. ``a == 0`` and ``alpha != 0``: the twist is a pivot rotation of unit ``i+1``
   (intersecting axes), ``pivot = +-|alpha|``;
3. ``a != 0`` and ``alpha != 0``: the twist is a port twist of unit ``i`` (eq. 6),
   ``port = alpha``;
4. ``d != 0`` (and ``a == 0``): a unit without a link, type 1 or 2.

What the rules leave open is chosen by the smallest residual: the input port of every
unit (Ip1: types 1/3, Ip2: types 2/4), the sign of each pivot twist, and the direction of
every joint axis but the first: ``alpha`` and ``alpha +- pi`` are one joint line with its
axis reversed (:func:`common.model.dh.flip_joints`), so 128 degrees on intersecting axes,
outside the pivot slot, is 52 degrees with the next axis reversed. :class:`JointMap` says
how a reversed joint turns: ``q_moirs = sign * q_dh + offset_rad``. All combinations are
scored at once, batched: ``sum |da| + sum |dd| + 0.1 m/rad * sum |dalpha|`` over the
joint-axis geometry; on equal scores (1e-9) fewer reversed joints win. Kinds follow the
assembly rules: as many H as epsilon allows with at least one L, H first.

Discrete mode snaps twists to the hardware grid (pivot slot -45..90 in 15 degree steps,
port holes every 30 degrees); ``continuous=True`` keeps them exact, as for a custom
printed twist unit (the grid warnings of :mod:`common.model.assembly` say so), and takes a
pivot outside the slot only where no in-slot choice exists (:data:`OUT_OF_SLOT_PENALTY_M`).

Verification builds the modular robot and extracts its DH table from its joint axes with
:func:`common.model.dh.dh_from_axes`, the same convention as for the input robot, and compares
them row by row: the residuals are what the hardware cannot realize. Link lengths and
offsets are fixed by the catalogue, so they are reported, never hidden.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from common.fabric.exceptions import DHError
from common.model.assembly import grid_warnings
from common.model.catalogue import Catalogue, default_catalogue
from common.model.dh import DHTable, dh_from_axes, row_residuals
from common.model.dh_search import (
    ANGLE_WEIGHT_M_PER_RAD,
    OUT_OF_SLOT_PENALTY_M,
    TOOL_REVERSED_PENALTY_M,
    Plan,
    readings,
    score_candidates,
)
from common.model.kinematics import KinematicModel, build_model, joint_axes, tool_placement
from common.model.sequence import Sequence, Unit, format_sequence

__all__ = [
    "ANGLE_WEIGHT_M_PER_RAD",
    "OUT_OF_SLOT_PENALTY_M",
    "TOOL_REVERSED_PENALTY_M",
    "DHConversion",
    "JointMap",
    "RowFidelity",
    "dh_to_sequence",
    "sequence_to_dh",
]

_TIE = 1e-9
_MAX_CANDIDATES = 65536


@dataclass(frozen=True, slots=True)
class RowFidelity:
    """How one DH row is realized, in the extraction's convention; the target is the table
    read with the reversed joints (``flipped_axes``: of joints ``row`` and ``row + 1``)."""

    row: int
    rule: str
    target: tuple[float, float, float]  # a_m, alpha_rad, d_m
    realized: tuple[float, float, float]
    error_a_m: float
    error_alpha_rad: float
    error_d_m: float
    tool: bool
    flipped_axes: tuple[int, ...] = ()


@dataclass(frozen=True, slots=True)
class JointMap:
    """How joint ``joint`` (1-based) of the table maps to the sequence's, in radians:
    ``q_moirs = sign * q_dh + offset_rad``. ``sign = -1``: the axis is reversed.

    The sequence's URDF and limits file are the sequence's own (its joints, its signs);
    ``dh_lower_rad``/``dh_upper_rad`` are those same position limits read in the table's q."""

    joint: int
    sign: int
    offset_rad: float
    dh_lower_rad: float
    dh_upper_rad: float

    @property
    def flipped(self) -> bool:
        return self.sign < 0


@dataclass(frozen=True, slots=True)
class DHConversion:
    sequence: Sequence
    continuous: bool
    rows: tuple[RowFidelity, ...]
    warnings: tuple[str, ...]
    candidates: int
    joints: tuple[JointMap, ...] = ()

    @property
    def text(self) -> str:
        return format_sequence(self.sequence)

    @property
    def flipped_joints(self) -> tuple[int, ...]:
        return tuple(j.joint for j in self.joints if j.flipped)

    def moirs_q(self, q_dh: ArrayLike) -> NDArray[np.float64]:
        """The sequence's joint angles for the table's (rad)."""
        sign, offset = np.array([(j.sign, j.offset_rad) for j in self.joints]).T
        return sign * np.asarray(q_dh, dtype=float).reshape(len(self.joints)) + offset

    def dh_q(self, q_moirs: ArrayLike) -> NDArray[np.float64]:
        """The table's joint angles for the sequence's (rad): the inverse of :meth:`moirs_q`."""
        sign, offset = np.array([(j.sign, j.offset_rad) for j in self.joints]).T
        return sign * (np.asarray(q_moirs, dtype=float).reshape(len(self.joints)) - offset)

    def max_errors(self, include_tool: bool = False) -> tuple[float, float, float]:
        rows = [r for r in self.rows if include_tool or not r.tool] or list(self.rows)
        return (
            max(r.error_a_m for r in rows),
            max(r.error_alpha_rad for r in rows),
            max(r.error_d_m for r in rows),
        )


def sequence_to_dh(sequence: Sequence, catalogue: Catalogue | None = None) -> DHTable:
    """The standard DH table of an assembled arm at q = 0, from its joint axes."""
    return _table_of(build_model(sequence, catalogue))


def _table_of(model: KinematicModel) -> DHTable:
    q = np.zeros(model.nq)
    points, dirs = joint_axes(model, q)
    return dh_from_axes(points, dirs, tool_placement(model, q))


def _kinds(n: int, cat: Catalogue) -> list[str]:
    strong = max(cat.actuators, key=lambda k: cat.actuators[k].peak_torque_nm)
    weak = min(cat.actuators, key=lambda k: cat.actuators[k].peak_torque_nm)
    eps_h, eps_l = cat.actuators[strong].epsilon, cat.actuators[weak].epsilon
    if n > eps_h + eps_l:
        raise DHError(
            f"DH table has {n} rows: the catalogue can build at most {eps_h + eps_l} joints "
            f"({eps_h} {strong} + {eps_l} {weak}, epsilon of Table 1)"
        )
    heavy = 1 if n == 1 else min(eps_h, n - 1)
    return [strong] * heavy + [weak] * (n - heavy)


def _units(plan: Plan, kinds: list[str], ports_ip2: np.ndarray, pivots: np.ndarray) -> Sequence:
    units = []
    for i, kind in enumerate(kinds):
        ip2 = bool(ports_ip2[i])
        k = (4 if ip2 else 3) if plan.link[i] else (2 if ip2 else 1)
        units.append(
            Unit(kind=kind, k=k, pivot_deg=float(pivots[i]) + 0.0, port_deg=plan.port_deg[i])
        )
    return Sequence(tuple(units))


def _joint_maps(
    kin: KinematicModel, flips: tuple[int, ...], target: DHTable, realized: DHTable
) -> tuple[JointMap, ...]:
    """``q_moirs = sign * q_dh + offset``: the offset makes the two tables' thetas equal."""
    out = []
    for j, (t, r) in enumerate(zip(target.rows, realized.rows, strict=True), start=1):
        sign = -1 if j in flips else 1
        offset = math.remainder(t.theta_rad - r.theta_rad, 2 * math.pi) + 0.0
        ends = sorted(sign * (x - offset) for x in (kin.lower_rad[j - 1], kin.upper_rad[j - 1]))
        out.append(JointMap(j, sign, offset, float(ends[0]), float(ends[1])))
    return tuple(out)


def dh_to_sequence(
    table: DHTable, *, continuous: bool = False, catalogue: Catalogue | None = None
) -> DHConversion:
    """A sequence that realizes ``table`` as closely as the catalogue allows, and how closely."""
    cat = catalogue or default_catalogue()
    n = len(table)
    if n == 0:
        raise DHError("DH table has no rows: expected one row per joint")
    kinds = _kinds(n, cat)
    options = readings(table, continuous, cat)
    if options[0].count > _MAX_CANDIDATES:
        raise DHError(
            f"{options[0].count} port and pivot combinations: expected at most {_MAX_CANDIDATES}"
        )
    total = sum(o.count for o in options)
    if total > _MAX_CANDIDATES:  # more joints than this catalogue's: fewest reversals first
        counts = np.cumsum([o.count for o in options])
        options = options[: int(np.searchsorted(counts, _MAX_CANDIDATES, side="right"))]
        total = int(counts[len(options) - 1])
    which, ip2, pivots, scores = score_candidates(options, cat)
    if continuous:
        grid = cat.twist_grid
        outside = (pivots < grid.pivot_min_deg - 1e-9) | (pivots > grid.pivot_max_deg + 1e-9)
        scores = scores + OUT_OF_SLOT_PENALTY_M * outside.sum(axis=1)
    # The first of equals: no reversed joint, Ip1 and the positive pivot first.
    best = int(np.flatnonzero(scores <= scores.min() + _TIE)[0])
    chosen = options[int(which[best])]
    sequence = _units(chosen.plan, kinds, ip2[best], pivots[best])
    # Verify through the reference kinematics, not the batched search above.
    kin = build_model(sequence, cat)
    realized = _table_of(kin)
    res = row_residuals(chosen.target, realized)
    rows = tuple(
        RowFidelity(
            row=i + 1,
            rule=chosen.plan.rules[i],
            target=(t.a_m, t.alpha_rad, t.d_m),
            realized=(r.a_m, r.alpha_rad, r.d_m),
            error_a_m=e[0],
            error_alpha_rad=e[1],
            error_d_m=e[2],
            tool=i == n - 1,
            flipped_axes=tuple(j for j in (i + 1, i + 2) if j in chosen.flips),
        )
        for i, (t, r, e) in enumerate(zip(chosen.target.rows, realized.rows, res, strict=True))
    )
    warnings = list(chosen.plan.warnings) + [str(w) for w in grid_warnings(sequence, cat)]
    if rows[-1].error_alpha_rad > math.pi / 2:
        warnings.append(
            f"row {n}: the tool's z axis points against the table's "
            f"({math.degrees(rows[-1].error_alpha_rad):.0f} deg apart): it faces the other way"
        )
    joints = _joint_maps(kin, chosen.flips, chosen.target, realized)
    return DHConversion(sequence, continuous, rows, tuple(warnings), total, joints)
