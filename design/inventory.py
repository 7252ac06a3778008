"""The inventory of modules on the shelf, and the twist values a search may use.

``H:3,L:3,links:3`` means three H joint modules, three L joint modules and three link
modules. ``twists:N`` (optional) caps the units that carry a non-zero twist (pivot or port):
each joint module has its adaptive twist unit, but a shelf may hold fewer set screws, printed
spacers or patience than units. Kinds are the catalogue's actuator letters.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from types import MappingProxyType

from common.fabric.exceptions import MoirsError
from common.model.catalogue import Catalogue, default_catalogue

__all__ = [
    "CUSTOM_PIVOT_STEP_DEG",
    "CUSTOM_PORT_STEP_DEG",
    "Inventory",
    "InventoryError",
    "TwistChoices",
    "parse_inventory",
    "twist_choices",
]

#: with ``--custom-twists``: the pivot is tried every 7.5° over -90..90°, the port every 15°
CUSTOM_PIVOT_STEP_DEG = 7.5
CUSTOM_PORT_STEP_DEG = 15.0


class InventoryError(MoirsError, ValueError):
    """A bad inventory or twist list; the message names the bad value and what was expected."""


@dataclass(frozen=True)
class Inventory:
    """Modules available: joint modules per actuator kind, link modules, twist cap (None: any)."""

    joints: Mapping[str, int]
    links: int
    twists: int | None = None

    def __str__(self) -> str:
        parts = [f"{k}:{n}" for k, n in self.joints.items()] + [f"links:{self.links}"]
        if self.twists is not None:
            parts.append(f"twists:{self.twists}")
        return ",".join(parts)


def parse_inventory(text: str, catalogue: Catalogue | None = None) -> Inventory:
    """Parse ``KIND:N,...,links:N[,twists:N]``; kinds absent from the text count 0."""
    cat = catalogue or default_catalogue()
    kinds = list(cat.actuators)
    expected = (
        f"NAME:COUNT items separated by commas, NAME one of {', '.join(kinds)}, links, twists"
    )
    counts: dict[str, int] = {}
    for raw in text.split(","):
        item = raw.strip()
        name, sep, value = item.partition(":")
        name, value = name.strip(), value.strip()
        if not sep or not name:
            raise InventoryError(f"inventory item {item!r}: expected {expected}")
        if name not in (*kinds, "links", "twists"):
            raise InventoryError(f"inventory item {item!r}: unknown module {name!r}; {expected}")
        if name in counts:
            raise InventoryError(f"inventory item {item!r}: {name} given twice, expected once")
        if not value.isdigit():
            raise InventoryError(
                f"inventory item {item!r}: count {value!r} is not a whole number >= 0"
            )
        counts[name] = int(value)
    joints = {k: counts.get(k, 0) for k in kinds}
    if sum(joints.values()) == 0:
        raise InventoryError(f"inventory {text!r} holds no joint module: expected e.g. H:3,L:3")
    return Inventory(
        joints=MappingProxyType(joints), links=counts.get("links", 0), twists=counts.get("twists")
    )


@dataclass(frozen=True)
class TwistChoices:
    """Twist values tried, degrees: pivots (every unit) and ports (units with a link)."""

    pivots_deg: tuple[float, ...]
    ports_deg: tuple[float, ...]
    custom: bool = False


def _grid(lo: float, hi: float, step: float) -> tuple[float, ...]:
    n = math.floor((hi - lo) / step + 1e-9)
    return tuple(round(lo + i * step, 9) + 0.0 for i in range(n + 1))


def _values(given: Sequence[float], what: str) -> tuple[float, ...]:
    out: list[float] = []
    for v in given:
        if not math.isfinite(v):
            raise InventoryError(f"{what} value {v!r}: expected a finite angle in degrees")
        if v not in out:
            out.append(float(v) + 0.0)
    if not out:
        raise InventoryError(f"{what}: expected at least one angle in degrees")
    if 0.0 not in out:
        out.insert(0, 0.0)  # no twist is always possible
    return tuple(out)


def twist_choices(
    catalogue: Catalogue | None = None,
    *,
    custom: bool = False,
    pivots_deg: Sequence[float] | None = None,
    ports_deg: Sequence[float] | None = None,
) -> TwistChoices:
    """The hardware grid (pivot slot, port holes) by default; finer, wider steps if ``custom``.

    Explicit ``pivots_deg``/``ports_deg`` lists replace the grid (0 is always added). Values
    off the hardware grid need ``custom``: they need a custom twist unit.
    """
    grid = (catalogue or default_catalogue()).twist_grid
    if custom:
        pivots = _grid(-90.0, 90.0, CUSTOM_PIVOT_STEP_DEG)
        ports = _grid(0.0, 360.0 - CUSTOM_PORT_STEP_DEG, CUSTOM_PORT_STEP_DEG)
    else:
        pivots = _grid(grid.pivot_min_deg, grid.pivot_max_deg, grid.pivot_step_deg)
        ports = _grid(0.0, 360.0 - grid.port_step_deg, grid.port_step_deg)
    if pivots_deg is not None:
        pivots = _values(pivots_deg, "pivot")
    if ports_deg is not None:
        ports = _values(ports_deg, "port")
    if not custom:
        on_grid = set(_grid(grid.pivot_min_deg, grid.pivot_max_deg, grid.pivot_step_deg))
        off = [p for p in pivots if p not in on_grid]
        off += [p for p in ports if not math.isclose(p % grid.port_step_deg, 0.0, abs_tol=1e-9)]
        if off:
            raise InventoryError(
                f"twist values {off} are off the hardware grid (pivot {grid.pivot_min_deg:g}.."
                f"{grid.pivot_max_deg:g}° in {grid.pivot_step_deg:g}° steps, port in "
                f"{grid.port_step_deg:g}° steps): pass --custom-twists to allow them"
            )
    # Sorted by size, zero first: the enumeration tries the plainest arms first.
    key = lambda v: (abs(v), v)  # noqa: E731
    return TwistChoices(tuple(sorted(pivots, key=key)), tuple(sorted(ports, key=key)), custom)
