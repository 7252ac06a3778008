"""Assembly rules (design.md §2, paper section 3) and the twist-grid check.

Rules:

1. The first joint module is H and the last is L. (A one-module arm has no
   module to carry and no last-but-first distinction; it may be either kind.)
2. H may be followed by H or L, and L only by L.
3. At most epsilon modules of each kind (Table 1: 3 of H, 3 of L).

"H" here means the catalogue's heaviest actuator and "L" its lightest, by peak
torque, so that a catalogue with more letters keeps the rule's meaning: a module
may only carry modules no stronger than itself.

Twists off the hardware grid are allowed (a custom twist unit can be printed)
but produce a :class:`GridWarning` naming the value, the offset and the nearest
realizable value.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from common.fabric.exceptions import AssemblyError
from common.model.catalogue import Catalogue, default_catalogue
from common.model.sequence import Sequence, Unit, format_number

__all__ = [
    "GridWarning",
    "RuleViolation",
    "check_assembly",
    "grid_warnings",
    "random_sequence",
    "rule_violations",
]


@dataclass(frozen=True, slots=True)
class RuleViolation:
    rule: int
    positions: tuple[int, ...]
    message: str


@dataclass(frozen=True, slots=True)
class GridWarning:
    """A twist off the hardware grid. Angles in degrees; ``position`` is 1-based."""

    position: int
    param: str
    value_deg: float
    nearest_deg: tuple[float, ...]
    offset_deg: float
    message: str

    def __str__(self) -> str:
        return self.message


def _strength(catalogue: Catalogue, kind: str) -> float:
    return catalogue.actuators[kind].peak_torque_nm


def rule_violations(sequence: Sequence, catalogue: Catalogue | None = None) -> list[RuleViolation]:
    """Every assembly rule the sequence breaks, in rule order."""
    cat = catalogue or default_catalogue()
    kinds = [u.kind for u in sequence.units]
    out: list[RuleViolation] = []
    strongest = max(cat.actuators, key=lambda k: _strength(cat, k))
    weakest = min(cat.actuators, key=lambda k: _strength(cat, k))
    n = len(kinds)
    if n >= 2:
        if kinds[0] != strongest:
            out.append(
                RuleViolation(
                    1,
                    (1,),
                    f"rule 1: module 1 is {kinds[0]}: the first joint module must be {strongest}",
                )
            )
        if kinds[-1] != weakest:
            out.append(
                RuleViolation(
                    1,
                    (n,),
                    f"rule 1: module {n} is {kinds[-1]}: the last joint module must be {weakest}",
                )
            )
    for i in range(1, n):
        if _strength(cat, kinds[i]) > _strength(cat, kinds[i - 1]):
            out.append(
                RuleViolation(
                    2,
                    (i, i + 1),
                    f"rule 2: module {i + 1} ({kinds[i]}) follows module {i} ({kinds[i - 1]}): "
                    f"{kinds[i - 1]} may only be followed by modules no stronger than itself",
                )
            )
    for kind, actuator in cat.actuators.items():
        positions = tuple(i + 1 for i, k in enumerate(kinds) if k == kind)
        if len(positions) > actuator.epsilon:
            out.append(
                RuleViolation(
                    3,
                    positions,
                    f"rule 3: {len(positions)} {kind} modules at positions "
                    f"{', '.join(map(str, positions))}: at most epsilon={actuator.epsilon}",
                )
            )
    return out


def check_assembly(sequence: Sequence, catalogue: Catalogue | None = None) -> list[GridWarning]:
    """Raise :class:`AssemblyError` on the first broken rule; return the grid warnings."""
    violations = rule_violations(sequence, catalogue)
    if violations:
        first = violations[0]
        extra = f" (and {len(violations) - 1} more)" if len(violations) > 1 else ""
        raise AssemblyError(first.message + extra, rule=first.rule, positions=first.positions)
    return grid_warnings(sequence, catalogue)


def _nearest_on_grid(value: float, step: float, lo: float, hi: float) -> tuple[float, ...]:
    clamped = min(max(value, lo), hi)
    below = lo + math.floor((clamped - lo) / step + 1e-9) * step
    above = min(below + step, hi)
    d_below, d_above = abs(value - below), abs(value - above)
    if math.isclose(d_below, d_above, abs_tol=1e-9) and below != above:
        return (below, above)
    return (below,) if d_below < d_above else (above,)


def grid_warnings(sequence: Sequence, catalogue: Catalogue | None = None) -> list[GridWarning]:
    """Twists off the pivot slot (15° from -45° to +90°) or the port holes (30°)."""
    grid = (catalogue or default_catalogue()).twist_grid
    out: list[GridWarning] = []
    for pos, unit in enumerate(sequence.units, start=1):
        checks = (
            ("pivot", unit.pivot_deg, grid.pivot_step_deg, grid.pivot_min_deg, grid.pivot_max_deg),
            # Port holes go all the way round: wrap to [0, 360).
            ("port", unit.port_deg % 360.0, grid.port_step_deg, 0.0, 360.0),
        )
        for param, value, step, lo, hi in checks:
            nearest = _nearest_on_grid(value, step, lo, hi)
            offset = abs(value - nearest[0])
            if offset < 1e-9:
                continue
            shown = tuple((v % 360.0 if param == "port" else v) for v in nearest)
            original = unit.pivot_deg if param == "pivot" else unit.port_deg
            near_text = " or ".join(f"{format_number(v)}°" for v in shown)
            why = (
                f"outside the slot's {format_number(lo)}° to {format_number(hi)}°"
                if param == "pivot" and not lo <= value <= hi
                else f"off the {format_number(step)}° grid"
            )
            out.append(
                GridWarning(
                    position=pos,
                    param=param,
                    value_deg=original,
                    nearest_deg=shown,
                    offset_deg=offset,
                    message=(
                        f"module {pos} {param}={format_number(original)}° is {why} by "
                        f"{format_number(round(offset, 6))}°: nearest realizable {near_text} "
                        "(needs a custom twist unit)"
                    ),
                )
            )
    return out


def random_sequence(
    rng: np.random.Generator,
    units: tuple[int, int] = (2, 6),
    catalogue: Catalogue | None = None,
) -> Sequence:
    """A random sequence that keeps the assembly rules, with every twist on the grid.

    ``units`` is the (smallest, largest) number of units; each count, each split between
    the strongest and the weakest actuator (rules 1-3), each unit type and each grid twist
    is equally likely. For sweeps over "any arm the rules accept"."""
    cat = catalogue or default_catalogue()
    grid = cat.twist_grid
    strongest = max(cat.actuators, key=lambda k: _strength(cat, k))
    weakest = min(cat.actuators, key=lambda k: _strength(cat, k))
    eps_strong, eps_weak = cat.actuators[strongest].epsilon, cat.actuators[weakest].epsilon
    lo, hi = max(units[0], 1), min(units[1], eps_strong + eps_weak)
    if lo > hi:
        raise ValueError(f"units={units!r}: expected 1 <= smallest <= largest <= {hi}")
    n = int(rng.integers(lo, hi + 1))
    # Rule 1: at least one of each when n >= 2; rule 3: at most epsilon of each.
    first = max(1, n - eps_weak) if n >= 2 else 1
    n_strong = int(rng.integers(first, min(eps_strong, n - 1 if n >= 2 else 1) + 1))
    pivots = np.arange(grid.pivot_min_deg, grid.pivot_max_deg + 1e-9, grid.pivot_step_deg)
    ports = np.arange(0.0, 360.0 - 1e-9, grid.port_step_deg)
    types = sorted(cat.unit_types)
    out = []
    for kind in strongest * n_strong + weakest * (n - n_strong):
        k = int(rng.choice(types))
        port = float(rng.choice(ports)) if cat.unit_types[k].link is not None else 0.0
        out.append(Unit(kind, k, float(rng.choice(pivots)), port))
    return Sequence(tuple(out))
