"""The assemblies an inventory allows, grouped in classes, with the rules and the symmetries.

A *class* fixes the joint modules in chain order and the number of link modules. That fixes
two of the three costs exactly: the number of modules (joints plus links) and the mass (the
parts of :mod:`common.model.catalogue`; twists weigh nothing). Within a class the search
chooses which units carry a link, each unit's input port (unit type 1-4) and its twists.

Pruning, all exact:

- **the rules** (:func:`common.model.assembly.rule_violations`): only kind orders the rules
  accept make a class; the inventory caps the counts;
- **the last port** (position targets): the last unit's port twist turns the tool about the
  axis through the tool point, which moves nothing a position target or the scene can see;
- **collinear twists**: a twist about an axis collinear with the neighbouring joint's axis
  (a pivot on the previous joint's axis, a port on the next joint's axis) only moves that
  joint's zero, so only the zero twist is kept (with the shipped catalogue every pivot sits
  z01 above the port it turns on, so this never fires there; a catalogue with a flat unit
  type would trigger it);
- **the twist cap** (``twists:N``): at most N units carry a non-zero twist.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from common.model.assembly import rule_violations
from common.model.catalogue import Catalogue, default_catalogue
from common.model.kinematics import rot_x, rot_y, translation
from common.model.sequence import Sequence, Unit
from design.inventory import Inventory, TwistChoices

__all__ = [
    "DesignClass",
    "absorbed_twist",
    "candidates",
    "class_size",
    "classes",
    "module_count",
    "sequence_mass_kg",
    "unit_options",
]


@dataclass(frozen=True)
class DesignClass:
    """Joint-module kinds in chain order and the number of link modules they carry."""

    kinds: tuple[str, ...]
    links: int
    mass_kg: float  # the lightest assembly of the class (exact when all links weigh the same)

    @property
    def modules(self) -> int:
        return len(self.kinds) + self.links

    def __str__(self) -> str:
        return f"{'-'.join(self.kinds)} + {self.links} link{'s' if self.links != 1 else ''}"


def _kind_mass(cat: Catalogue, kind: str) -> float:
    return sum(cat.part(p).mass_kg for p in cat.actuators[kind].part_names)


def _link_masses(cat: Catalogue) -> dict[int, float]:
    return {k: cat.part(t.link).mass_kg for k, t in cat.unit_types.items() if t.link is not None}


def sequence_mass_kg(sequence: Sequence, catalogue: Catalogue | None = None) -> float:
    """The arm's mass from the catalogue's parts, kg (no payload)."""
    cat = catalogue or default_catalogue()
    links = _link_masses(cat)
    return sum(_kind_mass(cat, u.kind) + links.get(u.k, 0.0) for u in sequence.units)


def module_count(sequence: Sequence, catalogue: Catalogue | None = None) -> int:
    """Joint modules plus link modules."""
    cat = catalogue or default_catalogue()
    return sum(1 + (cat.unit_types[u.k].link is not None) for u in sequence.units)


def classes(inventory: Inventory, catalogue: Catalogue | None = None) -> list[DesignClass]:
    """Every class the inventory and the rules allow, cheapest first (modules, then mass)."""
    cat = catalogue or default_catalogue()
    strength = {k: a.peak_torque_nm for k, a in cat.actuators.items()}
    kinds = sorted(inventory.joints, key=lambda k: (-strength[k], k))
    linked_types = sorted(_link_masses(cat))
    plain_types = sorted(k for k, t in cat.unit_types.items() if t.link is None)
    lightest_link = min(_link_masses(cat).values(), default=0.0)
    out: list[DesignClass] = []
    for counts in itertools.product(*(range(inventory.joints[k] + 1) for k in kinds)):
        # Rule 2 allows only strongest-first orders: one order per count vector.
        order = tuple(k for k, c in zip(kinds, counts, strict=True) for _ in range(c))
        if not order:
            continue
        probe = Sequence(tuple(Unit(k, plain_types[0] if plain_types else 1) for k in order))
        if rule_violations(probe, cat):
            continue
        max_links = min(inventory.links, len(order)) if linked_types else 0
        for links in range(max_links + 1):
            if links < len(order) and not plain_types:
                continue
            mass = sum(_kind_mass(cat, k) for k in order) + links * lightest_link
            out.append(DesignClass(order, links, mass))
    out.sort(key=lambda c: (c.modules, c.mass_kg, c.kinds, c.links))
    return out


def unit_options(
    kind: str,
    linked: bool,
    last: bool,
    choices: TwistChoices,
    position_only: bool,
    catalogue: Catalogue | None = None,
) -> list[Unit]:
    """Every unit of ``kind`` with (or without) a link, with the twists worth trying."""
    cat = catalogue or default_catalogue()
    types = sorted(k for k, t in cat.unit_types.items() if (t.link is not None) == linked)
    ports = (0.0,) if not linked or (last and position_only) else choices.ports_deg
    return [
        Unit(kind, k, pivot, port) for k in types for pivot in choices.pivots_deg for port in ports
    ]


def _collinear(p1: np.ndarray, d1: np.ndarray, p2: np.ndarray, d2: np.ndarray) -> bool:
    if np.linalg.norm(np.cross(d1, d2)) > 1e-9:
        return False
    w = p2 - p1
    return bool(np.linalg.norm(w - (w @ d1) * d1) < 1e-9)


def absorbed_twist(previous: Unit | None, unit: Unit, nxt: Unit | None, cat: Catalogue) -> bool:
    """Whether a twist of ``unit`` turns about a neighbouring joint's axis (see module doc)."""
    ut = cat.unit_types[unit.k]
    if unit.pivot_deg != 0 and previous is not None:
        pt = cat.unit_types[previous.k]
        out = translation(pt.x23_m, 0, 0) @ rot_x(math.radians(previous.port_deg))
        # Previous joint axis (z through its joint origin), in this unit's input frame.
        inv = np.linalg.inv(out)
        axis_p, axis_d = inv[:3, 3], inv[:3, 2]
        if _collinear(axis_p, axis_d, np.array([ut.x01_m, 0, ut.z01_m]), np.array([0, 1.0, 0])):
            return True
    if unit.port_deg != 0 and nxt is not None:
        nt = cat.unit_types[nxt.k]
        pivot = translation(nt.x01_m, 0, nt.z01_m) @ rot_y(math.radians(nxt.pivot_deg))
        joint = pivot @ translation(0, 0, nt.z12_m)
        if _collinear(joint[:3, 3], joint[:3, 2], np.zeros(3), np.array([1.0, 0, 0])):
            return True
    return False


def _placements(cls: DesignClass) -> Iterator[tuple[int, ...]]:
    return itertools.combinations(range(len(cls.kinds)), cls.links)


def _options(
    cls: DesignClass,
    linked: tuple[int, ...],
    choices: TwistChoices,
    position_only: bool,
    cat: Catalogue,
) -> list[list[Unit]]:
    n = len(cls.kinds)
    return [
        unit_options(k, i in linked, i == n - 1, choices, position_only, cat)
        for i, k in enumerate(cls.kinds)
    ]


def _twisted(unit: Unit) -> bool:
    return unit.pivot_deg != 0 or unit.port_deg != 0


def class_size(
    cls: DesignClass,
    choices: TwistChoices,
    position_only: bool = True,
    twists: int | None = None,
    catalogue: Catalogue | None = None,
) -> int:
    """How many candidates :func:`candidates` yields at most (before collinear pruning)."""
    cat = catalogue or default_catalogue()
    total = 0
    for linked in _placements(cls):
        # Count by number of twisted units: a polynomial product per placement.
        poly = np.array([1], dtype=object)
        for opts in _options(cls, linked, choices, position_only, cat):
            plain = sum(1 for u in opts if not _twisted(u))
            poly = np.convolve(poly, np.array([plain, len(opts) - plain], dtype=object))
        cap = len(poly) if twists is None else min(twists + 1, len(poly))
        total += int(sum(poly[:cap]))
    return total


def candidates(
    cls: DesignClass,
    choices: TwistChoices,
    position_only: bool = True,
    twists: int | None = None,
    catalogue: Catalogue | None = None,
) -> Iterator[Sequence]:
    """Every assembly of the class worth evaluating, in a fixed order (plainest first)."""
    cat = catalogue or default_catalogue()
    for linked in _placements(cls):
        for units in itertools.product(*_options(cls, linked, choices, position_only, cat)):
            if twists is not None and sum(map(_twisted, units)) > twists:
                continue
            if any(
                absorbed_twist(
                    units[i - 1] if i else None,
                    u,
                    units[i + 1] if i + 1 < len(units) else None,
                    cat,
                )
                for i, u in enumerate(units)
                if _twisted(u)
            ):
                continue
            yield Sequence(tuple(units))
