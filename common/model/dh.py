"""Standard DH tables: reading them, building their joint axes, and extracting them from axes.

Convention (standard, distal DH, as in the paper's Tables 2 and 3)::

    T_i = RotZ(theta_i) TransZ(d_i) TransX(a_i) RotX(alpha_i)

Row ``i`` relates joint ``i``'s axis (``z_{i-1}``) to the next line ``z_i``: joint
``i+1``'s axis, or for the last row the tool's z axis. ``a_i`` is the length of their
common normal ``x_i``, ``alpha_i`` the twist from ``z_{i-1}`` to ``z_i`` about ``x_i``,
``d_i`` the offset along ``z_{i-1}`` from ``x_{i-1}`` to ``x_i`` and ``theta_i`` the angle
from ``x_{i-1}`` to ``x_i`` about ``z_{i-1}`` at q = 0 (the joint's offset). Lengths in
metres, angles in radians.

:func:`dh_from_axes` extracts such a table from any chain of axes. Where DH leaves a
choice, it takes this one (so ``dh_from_axes(dh_axes(t))`` gives back any table ``t`` that
already follows it):

* frame 0: its origin is the base origin projected onto axis 1; ``x_0`` is the base x
  axis made perpendicular to axis 1 (the base y axis if x is along axis 1);
* ``a_i >= 0``: ``x_i`` points from ``z_{i-1}`` to ``z_i``;
* intersecting axes (``a_i = 0``): ``x_i = z_{i-1} x z_i``, so ``0 < alpha_i < pi``;
* parallel joint axes: the common normal goes through the previous origin, so ``d_i = 0``
  (the offset moves to the next row); for the tool row it goes through the tool origin;
* coincident axes: ``x_i = x_{i-1}``.

The axis flip (:func:`flip_joints`): reversing joint ``k``'s axis ``z_{k-1}`` keeps its line
and rotates frame ``k-1`` by pi about ``x_{k-1}``, so ``alpha_{k-1}`` and ``alpha_k`` gain pi,
``d_k`` and ``theta_k`` change sign, and the joint turns the other way (``q' = -q``). The
table describes the same lines, the same tool frame, with one axis reversed.

Files (:func:`load_dh`): CSV with the header ``a,alpha,d,theta`` (any column order, no
other columns), or YAML/JSON holding a list of rows ``{a: .., alpha: .., d: .., theta: ..}``
(or ``{"rows": [...]}``). Errors name the row, the column and the value.
"""

from __future__ import annotations

import csv
import io
import json
import math
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from numpy.typing import ArrayLike, NDArray

from common.fabric.exceptions import DHError

__all__ = [
    "COLUMNS",
    "DHRow",
    "DHTable",
    "dh_axes",
    "dh_base_frame",
    "dh_from_axes",
    "dh_rows_from_axes",
    "flip_joints",
    "load_dh",
    "parse_dh",
    "row_residuals",
]

COLUMNS = ("a", "alpha", "d", "theta")
_TOL = 1e-9
_Array = NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class DHRow:
    a_m: float
    alpha_rad: float
    d_m: float
    theta_rad: float


@dataclass(frozen=True, slots=True)
class DHTable:
    rows: tuple[DHRow, ...]

    def __len__(self) -> int:
        return len(self.rows)

    def as_array(self) -> _Array:
        return np.array([(r.a_m, r.alpha_rad, r.d_m, r.theta_rad) for r in self.rows]).reshape(
            -1, 4
        )


def _number(value: Any, where: str) -> float:
    if isinstance(value, bool):
        raise DHError(f"{where} = {value!r}: expected a number")
    if isinstance(value, str):
        try:
            number = float(value.strip())
        except ValueError:
            raise DHError(f"{where} = {value.strip()!r}: expected a number") from None
    elif isinstance(value, int | float):
        number = float(value)
    else:
        raise DHError(f"{where} = {value!r}: expected a number")
    if not math.isfinite(number):
        raise DHError(f"{where} = {value!r}: expected a finite number (not NaN or infinity)")
    return number


def _rows_from_mappings(items: Any, source: str) -> DHTable:
    if isinstance(items, dict) and set(items) == {"rows"}:
        items = items["rows"]
    if not isinstance(items, list):
        raise DHError(f"{source}: expected a list of rows with keys a, alpha, d, theta")
    rows = []
    for i, item in enumerate(items, start=1):
        if not isinstance(item, dict):
            raise DHError(
                f"{source} row {i} = {item!r}: expected a mapping with a, alpha, d, theta"
            )
        keys = set(map(str, item))
        if keys != set(COLUMNS):
            raise DHError(
                f"{source} row {i} has keys {', '.join(sorted(keys)) or '(none)'}: "
                f"expected exactly {', '.join(COLUMNS)}"
            )
        values = [_number(item[c], f"{source} row {i} {c}") for c in COLUMNS]
        rows.append(DHRow(*values))
    return DHTable(tuple(rows))


def _rows_from_csv(text: str, source: str) -> DHTable:
    reader = csv.reader(io.StringIO(text))
    lines = [row for row in reader if any(cell.strip() for cell in row)]
    if not lines:
        raise DHError(f"{source} is empty: expected a header a,alpha,d,theta and one row per joint")
    header = [cell.strip() for cell in lines[0]]
    if sorted(header) != sorted(COLUMNS) or len(header) != len(COLUMNS):
        raise DHError(f"{source} header {','.join(header)!r}: expected the columns a,alpha,d,theta")
    rows = []
    for i, cells in enumerate(lines[1:], start=1):
        if len(cells) != len(COLUMNS):
            raise DHError(f"{source} row {i} has {len(cells)} values: expected 4 (a,alpha,d,theta)")
        values = dict(zip(header, cells, strict=True))
        rows.append(DHRow(*(_number(values[c], f"{source} row {i} {c}") for c in COLUMNS)))
    return DHTable(tuple(rows))


def parse_dh(text: str, fmt: str, source: str = "DH table") -> DHTable:
    """Parse ``text`` as ``fmt`` ("csv", "yaml" or "json"); at least one row."""
    if fmt == "csv":
        table = _rows_from_csv(text, source)
    elif fmt in ("yaml", "json"):
        if not text.strip():
            raise DHError(f"{source} is empty: expected a list of rows with a, alpha, d, theta")
        try:
            data = json.loads(text) if fmt == "json" else yaml.safe_load(text)
        except (json.JSONDecodeError, yaml.YAMLError) as exc:
            raise DHError(f"{source} is not valid {fmt.upper()}: {exc}") from exc
        table = _rows_from_mappings(data, source)
    else:
        raise DHError(f"DH format {fmt!r}: expected csv, yaml or json")
    if not table.rows:
        raise DHError(f"{source} has no rows: expected one row per joint")
    return table


def load_dh(path: str | Path) -> DHTable:
    """Read a DH file; the format comes from the suffix (.csv, .yaml/.yml, .json)."""
    p = Path(path)
    fmt = {".csv": "csv", ".yaml": "yaml", ".yml": "yaml", ".json": "json"}.get(p.suffix.lower())
    if fmt is None:
        raise DHError(f"DH file {str(p)!r}: expected a .csv, .yaml, .yml or .json suffix")
    try:
        text = p.read_text()
    except OSError as exc:
        raise DHError(f"DH file {str(p)!r}: {exc.strerror}") from exc
    return parse_dh(text, fmt, source=f"DH file {p.name!r}")


def _dh_matrix(row: DHRow) -> _Array:
    ct, st = math.cos(row.theta_rad), math.sin(row.theta_rad)
    ca, sa = math.cos(row.alpha_rad), math.sin(row.alpha_rad)
    return np.array(
        [
            [ct, -st * ca, st * sa, row.a_m * ct],
            [st, ct * ca, -ct * sa, row.a_m * st],
            [0.0, sa, ca, row.d_m],
            [0.0, 0.0, 0.0, 1.0],
        ]
    )


def dh_axes(table: DHTable, q: ArrayLike | None = None) -> tuple[_Array, _Array, _Array]:
    """Joint axes of the DH robot at q (default 0): points (n, 3), directions (n, 3), oMtool."""
    n = len(table)
    q_arr = np.zeros(n) if q is None else np.asarray(q, dtype=float).reshape(n)
    frame = np.eye(4)
    points, dirs = np.empty((n, 3)), np.empty((n, 3))
    for i, row in enumerate(table.rows):
        points[i], dirs[i] = frame[:3, 3], frame[:3, 2]
        moved = DHRow(row.a_m, row.alpha_rad, row.d_m, row.theta_rad + q_arr[i])
        frame = frame @ _dh_matrix(moved)
    return points, dirs, frame


def _dot(u: _Array, w: _Array) -> _Array:
    return np.einsum("...i,...i->...", u, w)


def _norm(v: _Array) -> _Array:
    return np.sqrt(_dot(v, v))


def _unit(v: _Array) -> _Array:
    return v / _norm(v)[..., None]


def _cross(u: _Array, w: _Array) -> _Array:
    """u x w over the last axis (np.cross is several times slower on small rows)."""
    out = np.empty(np.broadcast_shapes(u.shape, w.shape))
    out[..., 0] = u[..., 1] * w[..., 2] - u[..., 2] * w[..., 1]
    out[..., 1] = u[..., 2] * w[..., 0] - u[..., 0] * w[..., 2]
    out[..., 2] = u[..., 0] * w[..., 1] - u[..., 1] * w[..., 0]
    return out


def _signed_angle(u: _Array, w: _Array, axis: _Array) -> _Array:
    return np.arctan2(_dot(_cross(u, w), axis), _dot(u, w))


def _frame0(p0: _Array, z: _Array, base: _Array) -> tuple[_Array, _Array]:
    """Origin and x axis of DH frame 0 (batched): the convention above."""
    origin = p0 + _dot(base[..., :3, 3] - p0, z)[..., None] * z
    x = base[..., :3, 0] - _dot(base[..., :3, 0], z)[..., None] * z
    y = base[..., :3, 1] - _dot(base[..., :3, 1], z)[..., None] * z
    return origin, _unit(np.where((_norm(x) < 1e-6)[..., None], y, x))


def dh_base_frame(points: ArrayLike, dirs: ArrayLike, base: ArrayLike | None = None) -> _Array:
    """DH frame 0 (4, 4) of a chain of axes, in the frame of the axes: the frame every row of
    :func:`dh_from_axes` is measured from. Two arms with equal tables have equal axes in it."""
    z = _unit(np.asarray(dirs, float).reshape(-1, 3)[0])
    b = np.eye(4) if base is None else np.asarray(base, float).reshape(4, 4)
    origin, x = _frame0(np.asarray(points, float).reshape(-1, 3)[0], z, b)
    frame = np.eye(4)
    frame[:3, 0], frame[:3, 1], frame[:3, 2], frame[:3, 3] = x, np.cross(z, x), z, origin
    return frame


def flip_joints(table: DHTable, joints: Iterable[int]) -> DHTable:
    """The same robot with the axes of ``joints`` (1-based) reversed (see above).

    Joint 1's axis is the base z axis: reversing it turns the base upside down, so only
    joints 2..n can be flipped."""
    rows = list(table.rows)
    for k in sorted(set(joints)):
        if not 2 <= k <= len(rows):
            raise DHError(f"joint {k}: expected a joint from 2 to {len(rows)} to flip")
        before, row = rows[k - 2], rows[k - 1]
        rows[k - 2] = DHRow(
            before.a_m, _wrap(before.alpha_rad + math.pi), before.d_m, before.theta_rad
        )
        rows[k - 1] = DHRow(row.a_m, _wrap(row.alpha_rad + math.pi), -row.d_m, -row.theta_rad)
    return DHTable(tuple(rows))


def dh_rows_from_axes(points: _Array, dirs: _Array, tool: _Array, base: _Array) -> _Array:
    """Batched :func:`dh_from_axes`: (..., n, 3), (..., n, 3), (..., 4, 4), (..., 4, 4) ->
    (..., n, 4) rows ``a, alpha, d, theta``. One implementation for one arm or thousands."""
    zs = _unit(dirs)
    n = zs.shape[-2]
    z = zs[..., 0, :]
    origin, x = _frame0(points[..., 0, :], z, base)
    out = np.empty((*zs.shape[:-2], n, 4))
    for i in range(n):
        last = i == n - 1
        p = tool[..., :3, 3] if last else points[..., i + 1, :]
        w = _unit(tool[..., :3, 2] if last else zs[..., i + 1, :])
        cross = _cross(z, w)
        parallel = (_norm(cross) < 1e-9)[..., None]
        r = origin - p
        b = _dot(z, w)
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (b * _dot(w, r) - _dot(z, r)) / (1.0 - b * b)
        # Parallel: the normal through the previous origin (tool row: through the tool origin).
        t_par = _dot(p - origin, z) if last else np.zeros_like(b)
        t = np.where(parallel[..., 0], t_par, t)
        foot = origin + t[..., None] * z
        other = p + _dot(foot - p, w)[..., None] * w
        v = other - foot
        a = _norm(v)
        with np.errstate(divide="ignore", invalid="ignore"):
            x_new = np.where(
                (a > _TOL)[..., None],
                v / a[..., None],
                np.where(parallel, x, cross / _norm(cross)[..., None]),
            )
        x_new = _unit(x_new - _dot(x_new, z)[..., None] * z)
        out[..., i, 0] = a
        out[..., i, 1] = _signed_angle(z, w, x_new)
        out[..., i, 2] = _dot(foot - origin, z)
        out[..., i, 3] = _signed_angle(x, x_new, z)
        origin, x, z = other, x_new, w
    return out


def dh_from_axes(
    points: ArrayLike, dirs: ArrayLike, tool: ArrayLike, base: ArrayLike | None = None
) -> DHTable:
    """The standard DH table of a chain of joint axes and a tool frame (conventions above)."""
    pts = np.asarray(points, float).reshape(-1, 3)
    rows = dh_rows_from_axes(
        pts,
        np.asarray(dirs, float).reshape(-1, 3),
        np.asarray(tool, float).reshape(4, 4),
        np.eye(4) if base is None else np.asarray(base, float).reshape(4, 4),
    )
    return DHTable(tuple(DHRow(*(float(v) for v in row)) for row in rows))


def _wrap(angle: float) -> float:
    return (angle + math.pi) % (2 * math.pi) - math.pi


def row_residuals(target: DHTable, realized: DHTable) -> list[tuple[float, float, float]]:
    """Per row (|da| m, |dalpha| rad, |dd| m) between two tables of one length."""
    if len(target) != len(realized):
        raise DHError(f"tables of {len(target)} and {len(realized)} rows: expected equal lengths")
    return [
        (abs(t.a_m - r.a_m), abs(_wrap(t.alpha_rad - r.alpha_rad)), abs(t.d_m - r.d_m))
        for t, r in zip(target.rows, realized.rows, strict=True)
    ]
