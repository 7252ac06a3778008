"""The module catalogue: actuators, casings, twist units and link modules, as data.

The catalogue is read from YAML (``common/model/catalogue/default.yaml``, plus any extra
files named by the ``MOIRS_CATALOGUE`` environment variable, separated by
``os.pathsep``, or passed to :func:`load_catalogue`). A later file adds parts,
actuator letters and unit types, or replaces entries of the same name, so a user
adds a longer link or another actuator without touching code.

Each part's mass, centre of mass and inertia tensor are computed once from its
primitives, in the part's own frame. Numbers the paper gives carry
``source: paper``; everything else is ``source: estimated``, and
:attr:`Part.estimated` lists which of a part's numbers are ours.
"""

from __future__ import annotations

import functools
import math
import os
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from common.fabric.exceptions import CatalogueError

__all__ = [
    "Actuator",
    "Catalogue",
    "Inertial",
    "Part",
    "Primitive",
    "TwistGrid",
    "UnitType",
    "default_catalogue",
    "load_catalogue",
]

DEFAULT_PATH = Path(__file__).with_name("catalogue") / "default.yaml"
ENV_VAR = "MOIRS_CATALOGUE"
_LOADER = getattr(yaml, "CSafeLoader", yaml.SafeLoader)
SHAPES = ("box", "cylinder", "sphere")
ROLES = ("actuator", "casing_in", "casing_out", "twist", "link")


@dataclass(frozen=True, slots=True)
class Primitive:
    """A solid primitive in its part's frame. Cylinders run along their local z.

    ``size_m`` is (x, y, z) for a box, (radius, length) for a cylinder and
    (radius,) for a sphere. ``xyz_m``/``rpy_rad`` place its centre.
    """

    shape: str
    size_m: tuple[float, ...]
    xyz_m: tuple[float, float, float]
    rpy_rad: tuple[float, float, float] = (0.0, 0.0, 0.0)

    @property
    def volume_m3(self) -> float:
        if self.shape == "box":
            return self.size_m[0] * self.size_m[1] * self.size_m[2]
        if self.shape == "cylinder":
            return math.pi * self.size_m[0] ** 2 * self.size_m[1]
        return 4.0 / 3.0 * math.pi * self.size_m[0] ** 3

    def inertia_about_centre(self, mass_kg: float) -> np.ndarray:
        """Inertia tensor (kg m^2) about the primitive's centre, in the part frame."""
        if self.shape == "box":
            x, y, z = self.size_m
            local = np.diag([y * y + z * z, x * x + z * z, x * x + y * y]) * mass_kg / 12.0
        elif self.shape == "cylinder":
            r, h = self.size_m
            side = mass_kg * (3 * r * r + h * h) / 12.0
            local = np.diag([side, side, mass_kg * r * r / 2.0])
        else:
            local = np.eye(3) * 0.4 * mass_kg * self.size_m[0] ** 2
        rot = _rpy_matrix(self.rpy_rad)
        return np.asarray(rot @ local @ rot.T)


@dataclass(frozen=True, slots=True)
class Inertial:
    """Mass (kg), centre of mass (m) and inertia about the COM (kg m^2), in the part frame."""

    mass_kg: float
    com_m: tuple[float, float, float]
    inertia_kgm2: tuple[tuple[float, float, float], ...]


@dataclass(frozen=True, slots=True)
class Part:
    """One physical part: geometry, inertial, and which of its numbers are estimated."""

    name: str
    role: str
    primitives: tuple[Primitive, ...]
    inertial: Inertial
    mass_source: str
    estimated: tuple[str, ...]

    @property
    def mass_kg(self) -> float:
        return self.inertial.mass_kg


@dataclass(frozen=True, slots=True)
class Actuator:
    """A joint-module variant: actuator (Table 1) plus its casings and twist unit."""

    kind: str
    name: str
    actuator: str
    casing_in: str
    casing_out: str
    twist_unit: str
    rated_speed_rpm: float
    nominal_torque_nm: float
    peak_torque_nm: float
    epsilon: int
    position_limit_rad: float
    pid: tuple[float, float, float]
    product_code: int

    @property
    def velocity_limit_rad_s(self) -> float:
        return self.rated_speed_rpm * 2.0 * math.pi / 60.0

    @property
    def part_names(self) -> tuple[str, str, str, str]:
        """The parts every unit of this kind carries, base side first."""
        return (self.twist_unit, self.casing_in, self.actuator, self.casing_out)


@dataclass(frozen=True, slots=True)
class UnitType:
    """A modular unit type, eqs. 7-10: its input port, offsets (m) and optional link."""

    k: int
    port: str
    x01_m: float
    z01_m: float
    z12_m: float
    link: str | None
    x23_m: float


@dataclass(frozen=True, slots=True)
class TwistGrid:
    """The twists the hardware realizes: pivot slot and port holes, in degrees."""

    pivot_min_deg: float
    pivot_max_deg: float
    pivot_step_deg: float
    port_step_deg: float


@dataclass(frozen=True, slots=True)
class Catalogue:
    parts: Mapping[str, Part]
    actuators: Mapping[str, Actuator]
    unit_types: Mapping[int, UnitType]
    twist_grid: TwistGrid
    sources: tuple[str, ...]

    def part(self, name: str) -> Part:
        try:
            return self.parts[name]
        except KeyError:
            raise CatalogueError(
                f"unknown part {name!r}: expected one of {', '.join(sorted(self.parts))}"
            ) from None


def _rpy_matrix(rpy: Iterable[float]) -> np.ndarray:
    r, p, y = rpy
    cr, sr, cp, sp, cy, sy = (
        math.cos(r),
        math.sin(r),
        math.cos(p),
        math.sin(p),
        math.cos(y),
        math.sin(y),
    )
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


def _value(entry: Any, where: str) -> Any:
    """Numbers are written either bare or as ``{value: ..., source: ...}``."""
    if isinstance(entry, Mapping):
        if "value" not in entry:
            raise CatalogueError(f"{where}: {dict(entry)!r} has no 'value'")
        return entry["value"]
    return entry


def _number(entry: Any, where: str) -> float:
    value = _value(entry, where)
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise CatalogueError(f"{where} = {value!r}: expected a finite number")
    return float(value)


def _source(entry: Any) -> str:
    return str(entry.get("source", "estimated")) if isinstance(entry, Mapping) else "estimated"


def _primitive(raw: Mapping[str, Any], where: str) -> Primitive:
    shape = raw.get("shape")
    if shape not in SHAPES:
        raise CatalogueError(f"{where}.shape = {shape!r}: expected one of {', '.join(SHAPES)}")
    if shape == "box":
        size = tuple(_number(v, f"{where}.size") for v in raw.get("size", ()))
        if len(size) != 3:
            raise CatalogueError(f"{where}.size = {raw.get('size')!r}: expected [x, y, z]")
    elif shape == "cylinder":
        size = (
            _number(raw.get("radius"), f"{where}.radius"),
            _number(raw.get("length"), f"{where}.length"),
        )
    else:
        size = (_number(raw.get("radius"), f"{where}.radius"),)
    if min(size) <= 0:
        raise CatalogueError(f"{where} size {size!r}: expected positive dimensions")
    xyz = tuple(_number(v, f"{where}.xyz") for v in raw.get("xyz", (0, 0, 0)))
    rpy = tuple(_number(v, f"{where}.rpy") for v in raw.get("rpy", (0, 0, 0)))
    if len(xyz) != 3 or len(rpy) != 3:
        raise CatalogueError(f"{where}: xyz and rpy need three numbers each")
    return Primitive(shape, size, (xyz[0], xyz[1], xyz[2]), (rpy[0], rpy[1], rpy[2]))


def _inertial(primitives: tuple[Primitive, ...], mass_kg: float) -> Inertial:
    """Uniform density over the primitives (overlaps are counted twice, a known small bias)."""
    volumes = np.array([p.volume_m3 for p in primitives])
    masses = mass_kg * volumes / volumes.sum()
    centres = np.array([p.xyz_m for p in primitives])
    com = (masses[:, None] * centres).sum(axis=0) / mass_kg
    inertia = np.zeros((3, 3))
    for prim, m, c in zip(primitives, masses, centres, strict=True):
        d = c - com
        inertia += prim.inertia_about_centre(float(m)) + m * (d @ d * np.eye(3) - np.outer(d, d))
    rows = tuple((float(r[0]), float(r[1]), float(r[2])) for r in inertia)
    return Inertial(float(mass_kg), (float(com[0]), float(com[1]), float(com[2])), rows)


def _part(name: str, raw: Mapping[str, Any], materials: Mapping[str, Any]) -> Part:
    where = f"parts.{name}"
    role = raw.get("role")
    if role not in ROLES:
        raise CatalogueError(f"{where}.role = {role!r}: expected one of {', '.join(ROLES)}")
    prims_raw = raw.get("primitives")
    if not prims_raw:
        raise CatalogueError(f"{where}: expected a non-empty list of primitives")
    prims = tuple(_primitive(p, f"{where}.primitives[{i}]") for i, p in enumerate(prims_raw))
    estimated = [f"primitives[{i}]" for i, p in enumerate(prims_raw) if _source(p) != "paper"]
    if "mass_kg" in raw:
        mass = _number(raw["mass_kg"], f"{where}.mass_kg")
        mass_source = _source(raw["mass_kg"])
    else:
        material = str(raw.get("material"))
        if material not in materials:
            raise CatalogueError(
                f"{where}: material {material!r} is unknown and no mass_kg is given: expected "
                f"one of {', '.join(sorted(materials))}"
            )
        density = _number(materials[material]["density_kg_m3"], f"materials.{material}")
        mass = density * sum(p.volume_m3 for p in prims)
        mass_source = "estimated"
    if mass <= 0:
        raise CatalogueError(f"{where} mass {mass!r} kg: expected a positive mass")
    if mass_source != "paper":
        estimated.append("mass_kg")
    estimated += ["com_m", "inertia_kgm2"]  # always computed from estimated geometry
    return Part(name, str(role), prims, _inertial(prims, mass), mass_source, tuple(estimated))


def _actuator(kind: str, raw: Mapping[str, Any], parts: Mapping[str, Part]) -> Actuator:
    where = f"actuators.{kind}"
    if len(kind) != 1 or not kind.isalpha() or not kind.isupper():
        raise CatalogueError(f"actuator letter {kind!r}: expected one upper-case letter")
    names = {}
    for role_key, role in (
        ("actuator", "actuator"),
        ("casing_in", "casing_in"),
        ("casing_out", "casing_out"),
        ("twist_unit", "twist"),
    ):
        part_name = str(raw.get(role_key))
        if part_name not in parts:
            raise CatalogueError(f"{where}.{role_key} = {part_name!r}: expected a part name")
        if parts[part_name].role != role:
            raise CatalogueError(f"{where}.{role_key} = {part_name!r}: expected a {role} part")
        names[role_key] = str(part_name)
    pid_raw = _value(raw.get("pid", [2.0, 0.0, 0.05]), f"{where}.pid")
    pid = tuple(_number(v, f"{where}.pid") for v in pid_raw)
    if len(pid) != 3:
        raise CatalogueError(f"{where}.pid = {pid_raw!r}: expected [P, I, D]")
    return Actuator(
        kind=kind,
        name=str(raw.get("name", kind)),
        rated_speed_rpm=_number(raw.get("rated_speed_rpm"), f"{where}.rated_speed_rpm"),
        nominal_torque_nm=_number(raw.get("nominal_torque_nm"), f"{where}.nominal_torque_nm"),
        peak_torque_nm=_number(raw.get("peak_torque_nm"), f"{where}.peak_torque_nm"),
        epsilon=int(_number(raw.get("epsilon"), f"{where}.epsilon")),
        position_limit_rad=math.radians(
            _number(raw.get("position_limit_deg", 170), f"{where}.position_limit_deg")
        ),
        pid=(pid[0], pid[1], pid[2]),
        product_code=int(_number(raw.get("product_code", 0), f"{where}.product_code")),
        **names,
    )


def _unit_type(key: Any, raw: Mapping[str, Any], parts: Mapping[str, Part]) -> UnitType:
    where = f"unit_types.{key}"
    if isinstance(key, bool) or not isinstance(key, int) or key < 1:
        raise CatalogueError(f"unit type {key!r}: expected a positive integer")
    link = raw.get("link")
    if link is not None and (link not in parts or parts[link].role != "link"):
        raise CatalogueError(f"{where}.link = {link!r}: expected the name of a link part")
    return UnitType(
        k=key,
        port=str(raw.get("port", "Ip1")),
        x01_m=_number(raw.get("x01"), f"{where}.x01"),
        z01_m=_number(raw.get("z01"), f"{where}.z01"),
        z12_m=_number(raw.get("z12"), f"{where}.z12"),
        link=link,
        x23_m=_number(raw.get("x23"), f"{where}.x23") if link is not None else 0.0,
    )


def _read(path: Path) -> dict[str, Any]:
    try:
        # The C loader, where the wheel has it, keeps `moirs urdf`'s cold start short.
        data = yaml.load(path.read_text(), Loader=_LOADER)

    except OSError as exc:
        raise CatalogueError(f"catalogue file {str(path)!r}: {exc.strerror}") from exc
    except yaml.YAMLError as exc:
        raise CatalogueError(f"catalogue file {str(path)!r} is not valid YAML: {exc}") from exc
    if not isinstance(data, dict):
        raise CatalogueError(f"catalogue file {str(path)!r}: expected a mapping at the top")
    return data


def load_catalogue(extra: Iterable[str | os.PathLike[str]] = (), *, base: bool = True) -> Catalogue:
    """Load the default catalogue (if ``base``) merged with ``extra`` files in order."""
    paths = ([DEFAULT_PATH] if base else []) + [Path(p) for p in extra]
    merged: dict[str, dict[Any, Any]] = {
        k: {} for k in ("materials", "parts", "actuators", "unit_types")
    }
    grid: dict[str, Any] = {}
    for path in paths:
        data = _read(path)
        for section in merged:
            merged[section].update(data.get(section) or {})
        grid.update(data.get("twist_grid") or {})
    parts = {name: _part(name, raw, merged["materials"]) for name, raw in merged["parts"].items()}
    actuators = {
        kind: _actuator(str(kind), raw, parts) for kind, raw in merged["actuators"].items()
    }
    units = {key: _unit_type(key, raw, parts) for key, raw in merged["unit_types"].items()}
    pivot = grid.get("pivot_deg", {})
    twist_grid = TwistGrid(
        pivot_min_deg=_number(pivot.get("min", -45), "twist_grid.pivot_deg.min"),
        pivot_max_deg=_number(pivot.get("max", 90), "twist_grid.pivot_deg.max"),
        pivot_step_deg=_number(pivot.get("step", 15), "twist_grid.pivot_deg.step"),
        port_step_deg=_number(grid.get("port_deg", {}).get("step", 30), "twist_grid.port_deg.step"),
    )
    if not actuators or not units:
        raise CatalogueError("catalogue defines no actuators or no unit types")
    return Catalogue(parts, actuators, units, twist_grid, tuple(str(p) for p in paths))


@functools.cache
def _cached(extra: tuple[str, ...]) -> Catalogue:
    return load_catalogue(extra)


def default_catalogue() -> Catalogue:
    """The default catalogue plus ``$MOIRS_CATALOGUE`` files, loaded once per process."""
    extra = tuple(p for p in os.environ.get(ENV_VAR, "").split(os.pathsep) if p)
    return _cached(extra)
