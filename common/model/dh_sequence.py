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
unit (Ip1: types 1/3, Ip2: types 2/4) and the sign of each pivot twist. All combinations
are tried at once, batched (2**n port choices times 2 signs per pivot twist); the
score is ``sum |da| + sum |dd| + 0.1 m/rad * sum |dalpha|`` over the joint-axis geometry.
The kinds follow the assembly rules: as many H as epsilon allows with at least one L, H
first.

Discrete mode snaps twists to the hardware grid (pivot slot -45..90 in 15 degree steps,
port holes every 30 degrees); ``continuous=True`` keeps them exact, as for a custom
printed twist unit (the grid warnings of :mod:`common.model.assembly` then say so).

Verification builds the modular robot and extracts its DH table from its joint axes with
:func:`common.model.dh.dh_from_axes`, the same convention as for the input robot, and compares
them row by row: the residuals are what the hardware cannot realize. Link lengths and
offsets are fixed by the catalogue, so they are reported, never hidden.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np

from common.fabric.exceptions import DHError
from common.model.assembly import grid_warnings
from common.model.catalogue import Catalogue, default_catalogue
from common.model.dh import DHTable, dh_axes, dh_from_axes, dh_rows_from_axes, row_residuals
from common.model.kinematics import build_model, joint_axes, rot_x, tool_placement, translation
from common.model.sequence import Sequence, Unit, format_sequence

__all__ = [
    "ANGLE_WEIGHT_M_PER_RAD",
    "DHConversion",
    "RowFidelity",
    "dh_to_sequence",
    "sequence_to_dh",
]

ANGLE_WEIGHT_M_PER_RAD = 0.1
_A_TOL_M = 1e-6
_ALPHA_TOL_RAD = 1e-6
_MAX_CANDIDATES = 65536


@dataclass(frozen=True, slots=True)
class RowFidelity:
    """How one DH row is realized. Target and realized values are in the extraction's convention."""

    row: int
    rule: str
    target: tuple[float, float, float]  # a_m, alpha_rad, d_m
    realized: tuple[float, float, float]
    error_a_m: float
    error_alpha_rad: float
    error_d_m: float
    tool: bool


@dataclass(frozen=True, slots=True)
class DHConversion:
    sequence: Sequence
    continuous: bool
    rows: tuple[RowFidelity, ...]
    warnings: tuple[str, ...]
    candidates: int

    @property
    def text(self) -> str:
        return format_sequence(self.sequence)

    def max_errors(self, include_tool: bool = False) -> tuple[float, float, float]:
        rows = [r for r in self.rows if include_tool or not r.tool] or list(self.rows)
        return (
            max(r.error_a_m for r in rows),
            max(r.error_alpha_rad for r in rows),
            max(r.error_d_m for r in rows),
        )


def sequence_to_dh(sequence: Sequence, catalogue: Catalogue | None = None) -> DHTable:
    """The standard DH table of an assembled arm at q = 0, from its joint axes."""
    model = build_model(sequence, catalogue)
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


def _snap(value_deg: float, step: float, lo: float, hi: float) -> float:
    return float(min(max(round(value_deg / step) * step, lo), hi))


def _wrap_deg(value: float) -> float:
    wrapped = (value + 180.0) % 360.0 - 180.0
    return 180.0 if wrapped == -180.0 else wrapped + 0.0


@dataclass(frozen=True, slots=True)
class _Plan:
    """The structure the rules fix: links, port twists, and the pivot choices per unit."""

    link: tuple[bool, ...]
    port_deg: tuple[float, ...]
    pivot_options: tuple[tuple[float, ...], ...]
    rules: tuple[str, ...]
    warnings: tuple[str, ...]


def _plan(target: DHTable, continuous: bool, cat: Catalogue) -> _Plan:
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
            rules.append(
                "2: a = 0, alpha != 0 -> pivot twist of the next unit"
                if twist
                else "4: a = 0 -> no link"
            )
            if last:
                if twist:
                    warnings.append(
                        f"row {i + 1}: the tool twist alpha={row.alpha_rad:.4g} rad on "
                        "intersecting axes needs a pivot after the last unit, which does not exist"
                    )
                continue
            mag = abs(alpha_deg)
            if not twist:
                pivots.append((0.0,))
            elif continuous:
                pivots.append((mag, -mag))
            else:
                options = {
                    _snap(s * mag, grid.pivot_step_deg, grid.pivot_min_deg, grid.pivot_max_deg)
                    for s in (1, -1)
                }
                pivots.append(tuple(sorted(options, reverse=True)))
    return _Plan(tuple(link), tuple(port), tuple(pivots), tuple(rules), tuple(warnings))


def _units(plan: _Plan, kinds: list[str], ports_ip2: np.ndarray, pivots: np.ndarray) -> Sequence:
    units = []
    for i, kind in enumerate(kinds):
        ip2 = bool(ports_ip2[i])
        k = (4 if ip2 else 3) if plan.link[i] else (2 if ip2 else 1)
        units.append(
            Unit(kind=kind, k=k, pivot_deg=float(pivots[i]) + 0.0, port_deg=plan.port_deg[i])
        )
    return Sequence(tuple(units))


def _candidate_rows(
    plan: _Plan, ip2: np.ndarray, pivot_deg: np.ndarray, cat: Catalogue
) -> np.ndarray:
    """DH rows (C, n, 4) of C candidates at once: eqs. 4-6 with q = 0, batched."""
    count, n = ip2.shape
    frame = np.broadcast_to(np.eye(4), (count, 4, 4)).copy()
    points, dirs = np.empty((count, n, 3)), np.empty((count, n, 3))
    for i in range(n):
        t1 = cat.unit_types[3 if plan.link[i] else 1]
        t2 = cat.unit_types[4 if plan.link[i] else 2]
        x01 = np.where(ip2[:, i], t2.x01_m, t1.x01_m)
        z01 = np.where(ip2[:, i], t2.z01_m, t1.z01_m)
        z12 = np.where(ip2[:, i], t2.z12_m, t1.z12_m)
        beta = np.radians(pivot_deg[:, i])
        cb, sb = np.cos(beta), np.sin(beta)
        step = np.zeros((count, 4, 4))
        step[:, 0, 0], step[:, 0, 2], step[:, 1, 1] = cb, sb, 1.0
        step[:, 2, 0], step[:, 2, 2], step[:, 3, 3] = -sb, cb, 1.0
        step[:, 0, 3], step[:, 2, 3] = x01 + z12 * sb, z01 + z12 * cb
        frame = frame @ step
        points[:, i], dirs[:, i] = frame[:, :3, 3], frame[:, :3, 2]
        frame = frame @ (translation(t1.x23_m, 0.0, 0.0) @ rot_x(math.radians(plan.port_deg[i])))
    return dh_rows_from_axes(points, dirs, frame, np.broadcast_to(np.eye(4), (count, 4, 4)))


def _scores(target: np.ndarray, rows: np.ndarray) -> np.ndarray:
    err = np.abs(rows[..., :3] - target[:, :3])
    err[..., 1] = np.abs((rows[..., 1] - target[:, 1] + math.pi) % (2 * math.pi) - math.pi)
    return np.asarray(
        err[..., 0].sum(-1) + err[..., 2].sum(-1) + ANGLE_WEIGHT_M_PER_RAD * err[..., 1].sum(-1)
    )


def dh_to_sequence(
    table: DHTable, *, continuous: bool = False, catalogue: Catalogue | None = None
) -> DHConversion:
    """A sequence that realizes ``table`` as closely as the catalogue allows, and how closely."""
    cat = catalogue or default_catalogue()
    n = len(table)
    if n == 0:
        raise DHError("DH table has no rows: expected one row per joint")
    kinds = _kinds(n, cat)
    # Compare in one convention: the input robot's own axes, extracted like ours.
    points, dirs, tool = dh_axes(table)
    target = dh_from_axes(points, dirs, tool)
    plan = _plan(table, continuous, cat)
    total = 2**n * math.prod(len(p) for p in plan.pivot_options)
    if total > _MAX_CANDIDATES:
        raise DHError(f"{total} port and pivot combinations: expected at most {_MAX_CANDIDATES}")
    combos = list(itertools.product(*([(False, True)] * n), *plan.pivot_options))
    grid = np.array(combos, dtype=float).reshape(len(combos), 2 * n)
    ip2, pivots = grid[:, :n].astype(bool), grid[:, n:]
    scores = _scores(target.as_array(), _candidate_rows(plan, ip2, pivots, cat))
    best = int(np.argmin(scores))  # the first of equals: Ip1 and the positive pivot first
    sequence = _units(plan, kinds, ip2[best], pivots[best])
    # Verify through the reference kinematics, not the batched search above.
    realized = sequence_to_dh(sequence, cat)
    res = row_residuals(target, realized)
    rows = tuple(
        RowFidelity(
            row=i + 1,
            rule=plan.rules[i],
            target=(t.a_m, t.alpha_rad, t.d_m),
            realized=(r.a_m, r.alpha_rad, r.d_m),
            error_a_m=e[0],
            error_alpha_rad=e[1],
            error_d_m=e[2],
            tool=i == n - 1,
        )
        for i, (t, r, e) in enumerate(zip(target.rows, realized.rows, res, strict=True))
    )
    warnings = list(plan.warnings) + [str(w) for w in grid_warnings(sequence, cat)]
    return DHConversion(sequence, continuous, rows, tuple(warnings), total)
