"""The batched search behind :func:`common.model.dh_sequence.dh_to_sequence`.

:func:`plan_of` applies the paper's rules to one reading of a table (some joints
reversed, or none); :func:`readings` makes every reading; :func:`score_candidates` builds
every candidate of every reading at once (eqs. 4-6 at q = 0, column-wise) and scores it
against that reading's target. docs/dh-conversion.md has the rules, score and axis flip.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np

from common.model.catalogue import Catalogue
from common.model.dh import DHRow, DHTable, dh_axes, dh_rows_from_axes, flip_joints

__all__ = [
    "ANGLE_WEIGHT_M_PER_RAD",
    "GRID_SNAP_TOL_DEG",
    "OUT_OF_SLOT_PENALTY_M",
    "TOOL_REVERSED_PENALTY_M",
    "Plan",
    "Reading",
    "plan_of",
    "readings",
    "score_candidates",
]

ANGLE_WEIGHT_M_PER_RAD = 0.1
OUT_OF_SLOT_PENALTY_M = 1.0  # continuous mode: a pivot outside the slot needs a custom unit
#: continuous mode: a pivot this close to a whole degree may also be read as that degree, a
#: candidate beside the exact value (the exact one wins unless it is outside the slot: π/2
#: written 1.5708 rad is 90.0002 deg, just past the slot's 90)
GRID_SNAP_TOL_DEG = 0.05
TOOL_REVERSED_PENALTY_M = 1e-3  # only breaks ties: which way the tool faces is the tool's
_A_TOL_M = 1e-6
_ALPHA_TOL_RAD = 1e-6


def _snap(value_deg: float, step: float, lo: float, hi: float) -> float:
    return float(min(max(round(value_deg / step) * step, lo), hi))


def _with_whole(value_deg: float) -> tuple[float, ...]:
    """``value_deg``, and the whole degree within :data:`GRID_SNAP_TOL_DEG` of it if any."""
    whole = float(round(value_deg))
    near = whole != value_deg and abs(whole - value_deg) <= GRID_SNAP_TOL_DEG
    return (value_deg, whole) if near else (value_deg,)


def _wrap_deg(value: float) -> float:
    wrapped = (value + 180.0) % 360.0 - 180.0
    return 180.0 if wrapped == -180.0 else wrapped + 0.0


@dataclass(frozen=True, slots=True)
class Plan:
    """The structure the rules fix: links, port twists, and the pivot choices per unit."""

    link: tuple[bool, ...]
    port_deg: tuple[float, ...]
    pivot_options: tuple[tuple[float, ...], ...]
    rules: tuple[str, ...]
    warnings: tuple[str, ...]


def plan_of(target: DHTable, continuous: bool, cat: Catalogue) -> Plan:
    grid = cat.twist_grid
    n = len(target)
    link, port, rules, warnings = [], [], [], []
    pivots: list[tuple[float, ...]] = [(0.0,)]
    for i, row in enumerate(target.rows):
        has_a = abs(row.a_m) > _A_TOL_M
        twist = abs(row.alpha_rad) > _ALPHA_TOL_RAD
        # Rounded to 1e-9 degrees so that 30 degrees reads as 30, not 29.999999999999996.
        alpha_deg = round(math.degrees(row.alpha_rad), 9)
        last = i == n - 1
        link.append(has_a)
        if has_a:
            value = alpha_deg if continuous else _snap(alpha_deg, grid.port_step_deg, -180, 180)
            port.append(_wrap_deg(value) if twist else 0.0)
            rules.append(
                "1+3: a != 0 -> link, alpha as port twist" if twist else "1: a != 0 -> link"
            )
            if not last:
                pivots.append((0.0,))
        else:
            port.append(0.0)
            tool_reversed = last and abs(abs(alpha_deg) - 180.0) < math.degrees(_ALPHA_TOL_RAD)
            rules.append(
                "4: a = 0 -> no link (the tool faces the other way)"
                if tool_reversed
                else "2: a = 0, alpha != 0 -> pivot twist of the next unit"
                if twist
                else "4: a = 0 -> no link"
            )
            if last:
                if twist and not tool_reversed:
                    warnings.append(
                        f"row {i + 1}: the tool twist alpha={row.alpha_rad:.4g} rad on "
                        "intersecting axes needs a pivot after the last unit, which does not exist"
                    )
                continue
            mag = abs(alpha_deg)
            if not twist:
                pivots.append((0.0,))
            elif continuous:
                pivots.append(tuple(s * m for m in _with_whole(mag) for s in (1, -1)))
            else:
                options = {
                    _snap(s * mag, grid.pivot_step_deg, grid.pivot_min_deg, grid.pivot_max_deg)
                    for s in (1, -1)
                }
                pivots.append(tuple(sorted(options, reverse=True)))
    return Plan(tuple(link), tuple(port), tuple(pivots), tuple(rules), tuple(warnings))


def _candidate_rows(
    link: tuple[bool, ...],
    ip2: np.ndarray,
    pivot_deg: np.ndarray,
    port_deg: np.ndarray,
    cat: Catalogue,
) -> np.ndarray:
    """DH rows (C, n, 4) of C candidates at once: eqs. 4-6 with q = 0, batched."""
    count, n = ip2.shape
    # The frame as columns x, y, z and origin p: each step below is a rotation about y
    # (pivot) or x (port) and a shift, done column-wise (stacked 4x4 products are slower).
    x, y, z = (np.broadcast_to(e, (count, 3)).copy() for e in np.eye(3))
    p = np.zeros((count, 3))
    points, dirs = np.empty((count, n, 3)), np.empty((count, n, 3))
    for i in range(n):
        t1 = cat.unit_types[3 if link[i] else 1]
        t2 = cat.unit_types[4 if link[i] else 2]
        x01 = np.where(ip2[:, i], t2.x01_m, t1.x01_m)[:, None]
        z01 = np.where(ip2[:, i], t2.z01_m, t1.z01_m)[:, None]
        z12 = np.where(ip2[:, i], t2.z12_m, t1.z12_m)[:, None]
        beta = np.radians(pivot_deg[:, i])[:, None]
        cb, sb = np.cos(beta), np.sin(beta)
        # input_M_pivot (eq. 4) = TransXZ(x01, z01) RotY(beta), then z12 along the new z.
        p = p + x * x01 + z * z01
        x, z = cb * x - sb * z, sb * x + cb * z
        p = p + z * z12
        points[:, i], dirs[:, i] = p, z
        # joint_M_output (eq. 6) = TransX(x23) RotX(port).
        gamma = np.radians(port_deg[:, i])[:, None]
        cg, sg = np.cos(gamma), np.sin(gamma)
        p = p + x * t1.x23_m
        y, z = cg * y + sg * z, cg * z - sg * y
    frame = np.zeros((count, 4, 4))
    frame[:, :3, 0], frame[:, :3, 1], frame[:, :3, 2], frame[:, :3, 3] = x, y, z, p
    frame[:, 3, 3] = 1.0
    return dh_rows_from_axes(points, dirs, frame, np.broadcast_to(np.eye(4), (count, 4, 4)))


def _scores(target: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """Score per candidate; ``target`` (C, n, 4) or (n, 4), ``rows`` (C, n, 4)."""
    err = np.abs(rows[..., :3] - target[..., :3])
    err[..., 1] = np.abs((rows[..., 1] - target[..., 1] + math.pi) % (2 * math.pi) - math.pi)
    # The tool row as a line, and a tool facing the other way only breaks ties: reversing the
    # last joint to realize a twist may turn the tool round (the row and a warning say so).
    reversed_tool = err[..., -1, 1] > math.pi / 2
    err[..., -1, 1] = np.where(reversed_tool, math.pi - err[..., -1, 1], err[..., -1, 1])
    return np.asarray(
        err[..., 0].sum(-1)
        + err[..., 2].sum(-1)
        + ANGLE_WEIGHT_M_PER_RAD * err[..., 1].sum(-1)
        + TOOL_REVERSED_PENALTY_M * reversed_tool
    )


@dataclass(frozen=True, slots=True)
class Reading:
    """One choice of reversed joints: the table read that way, its target and its plan."""

    flips: tuple[int, ...]
    target: DHTable
    plan: Plan

    @property
    def count(self) -> int:
        return int(2 ** len(self.plan.link) * math.prod(len(p) for p in self.plan.pivot_options))


def readings(table: DHTable, continuous: bool, cat: Catalogue) -> list[Reading]:
    """The subsets of joints 2..n to try reversed, fewest first (they win ties)."""
    # Every joint but the first: a reversed axis can bring a pivot into its slot, and it
    # changes the sign of the offsets d along it, which the unit heights cannot.
    free = range(2, len(table) + 1)
    subsets = [c for r in range(len(table)) for c in itertools.combinations(free, r)]
    tables = [flip_joints(table, flips) for flips in subsets]
    # Compare in one convention: the input robot's own axes, extracted like ours (batched).
    points, dirs, tools = (np.stack(x) for x in zip(*(dh_axes(t) for t in tables), strict=True))
    base = np.broadcast_to(np.eye(4), tools.shape)
    targets = dh_rows_from_axes(points, dirs, tools, base)
    return [
        Reading(
            flips, DHTable(tuple(DHRow(*map(float, r)) for r in rows)), plan_of(t, continuous, cat)
        )
        for flips, t, rows in zip(subsets, tables, targets, strict=True)
    ]


def score_candidates(
    options: list[Reading], cat: Catalogue
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Option index, Ip2 choice and pivots (C, n) of every candidate, and their scores."""
    idx, ip2s, pivots, ports = [], [], [], []
    for k, opt in enumerate(options):
        n = len(opt.plan.link)
        combos = list(itertools.product(*([(False, True)] * n), *opt.plan.pivot_options))
        grid = np.array(combos, dtype=float).reshape(len(combos), 2 * n)
        idx.append(np.full(len(combos), k))
        ip2s.append(grid[:, :n].astype(bool))
        pivots.append(grid[:, n:])
        ports.append(np.broadcast_to(np.array(opt.plan.port_deg), (len(combos), n)))
    which, ip2, pivot, port = (np.concatenate(x) for x in (idx, ip2s, pivots, ports))
    targets = np.stack([opt.target.as_array() for opt in options])[which]
    scores = _scores(targets, _candidate_rows(options[0].plan.link, ip2, pivot, port, cat))
    return which, ip2, pivot, scores
