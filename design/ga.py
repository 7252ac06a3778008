"""A genetic algorithm over the assemblies of one class, and a hill climb to polish its best.

:class:`Genes` draws, crosses and mutates assemblies of a class (:mod:`design.enumerate`):
every one it makes has the class's kinds in order and exactly its number of links, with unit
options from :func:`design.enumerate.unit_options` (so the same pruning), and at most
``twists:N`` twisted units. :func:`evolve` runs:

- a population of ``POPULATION``, the best ``ELITE`` kept;
- parents by tournaments of three; uniform crossover of units where both parents carry their
  links on the same units; one or two mutations per child: a unit re-drawn, a twist moved to a
  neighbouring value or the other input port, or a link moved to another unit;
- until ``budget`` distinct arms, ``STALE_GENERATIONS`` generations that bred nothing new,
  ``HOPELESS_GENERATIONS`` generations in which no arm had a single target within kinematic
  reach (a class of arms all too short or too long is very unlikely to hold a feasible one),
  or, while none is feasible, ``STUCK_GENERATIONS`` generations without a better arm;
- then a hill climb from the ``POLISH_STARTS`` best feasible arms: every arm one change away
  (one unit's pivot, port or input port) is scored, and the best taken while it improves.

Scoring is the caller's (a batch at a time, so that it can run on every core), and so is the
fitness (smaller is better). The random generator is seeded from ``seed`` alone, and every
batch is formed before it is scored: the run is a function of the seed and the scores.
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable
from typing import Any

import numpy as np

from common.model.catalogue import Catalogue
from common.model.sequence import Sequence as Arm
from common.model.sequence import Unit, format_sequence
from design.enumerate import DesignClass, unit_options
from design.evaluate import Evaluation
from design.inventory import TwistChoices

__all__ = ["ELITE", "POPULATION", "Genes", "evolve"]

POPULATION = 40
ELITE = 4
STALE_GENERATIONS = 40
HOPELESS_GENERATIONS = 8
STUCK_GENERATIONS = 10
POLISH_STARTS = 3
POLISH_ROUNDS = 4

Score = Callable[[list[Arm]], list[Evaluation]]
Fitness = Callable[[Evaluation], tuple[Any, ...]]


class Genes:
    """Random assemblies of one class, and their crossover and mutation."""

    def __init__(
        self,
        cls: DesignClass,
        choices: TwistChoices,
        position_only: bool,
        twists: int | None,
        catalogue: Catalogue,
    ) -> None:
        self.cls, self.cap = cls, twists
        self.rng = np.random.default_rng(0)
        n = len(cls.kinds)
        self.options = {
            (i, linked): unit_options(kind, linked, i == n - 1, choices, position_only, catalogue)
            for i, kind in enumerate(cls.kinds)
            for linked in (False, True)
        }
        self.linked_types = {k for k, t in catalogue.unit_types.items() if t.link is not None}

    def _draw(self, i: int, linked: bool) -> Unit:
        opts = self.options[(i, linked)]
        return opts[int(self.rng.integers(len(opts)))]

    def _linked(self, arm: Arm) -> tuple[bool, ...]:
        return tuple(u.k in self.linked_types for u in arm.units)

    def random(self) -> Arm:
        n = len(self.cls.kinds)
        linked = {int(i) for i in self.rng.choice(n, self.cls.links, replace=False)}
        return self.capped(Arm(tuple(self._draw(i, i in linked) for i in range(n))))

    def capped(self, arm: Arm) -> Arm:
        """Zero the twists of random units until at most ``twists:N`` carry one."""
        units = list(arm.units)
        twisted = [i for i, u in enumerate(units) if u.pivot_deg or u.port_deg]
        if self.cap is None or len(twisted) <= self.cap:
            return arm
        for i in self.rng.choice(twisted, len(twisted) - self.cap, replace=False):
            u = units[int(i)]
            units[int(i)] = Unit(u.kind, u.k)
        return Arm(tuple(units))

    def _near(self, i: int, linked: bool, unit: Unit) -> list[Unit]:
        """Options of unit i one change away: another pivot, port or input port."""
        return [
            v
            for v in self.options[(i, linked)]
            if (v.k == unit.k) + (v.pivot_deg == unit.pivot_deg) + (v.port_deg == unit.port_deg)
            == 2
        ]

    def neighbours(self, arm: Arm) -> list[Arm]:
        """Every arm that differs from ``arm`` in one unit's pivot, port or input port."""
        linked = self._linked(arm)
        return [
            self.capped(Arm((*arm.units[:i], v, *arm.units[i + 1 :])))
            for i, u in enumerate(arm.units)
            for v in self._near(i, linked[i], u)
        ]

    def cross(self, a: Arm, b: Arm) -> Arm:
        if self._linked(a) != self._linked(b):
            return a
        pick = self.rng.random(len(a.units)) < 0.5
        return Arm(tuple(ua if p else ub for ua, ub, p in zip(a.units, b.units, pick, strict=True)))

    def mutate(self, arm: Arm) -> Arm:
        units, linked, n = list(arm.units), self._linked(arm), len(arm.units)
        roll = self.rng.random()
        if roll < 0.2 and 0 < self.cls.links < n:  # move a link to another unit
            a = int(self.rng.choice([i for i in range(n) if linked[i]]))
            b = int(self.rng.choice([i for i in range(n) if not linked[i]]))
            units[a], units[b] = self._draw(a, False), self._draw(b, True)
        elif roll < 0.6:  # re-draw a unit
            i = int(self.rng.integers(n))
            units[i] = self._draw(i, linked[i])
        else:  # one change to one unit
            i = int(self.rng.integers(n))
            near = self._near(i, linked[i], units[i])
            if near:
                units[i] = near[int(self.rng.integers(len(near)))]
        return self.capped(Arm(tuple(units)))


def evolve(
    genes: Genes,
    score: Score,
    fitness: Fitness,
    *,
    budget: int,
    seed: str,
    parse: Callable[[str], Arm],
) -> None:
    """Run the GA and the hill climb (see the module doc); ``score`` sees every arm made."""
    digest = hashlib.sha256(seed.encode()).digest()
    rng = genes.rng = np.random.default_rng(int.from_bytes(digest[:8], "little"))
    seen: dict[str, Evaluation] = {}

    def run(arms: list[Arm]) -> list[tuple[Evaluation, Arm]]:
        evs = score(arms)
        seen.update((e.sequence, e) for e in evs)
        return sorted(zip(evs, arms, strict=True), key=lambda p: fitness(p[0]))

    scored = run([genes.random() for _ in range(POPULATION)])
    best, stale, generation, last_gain = fitness(scored[0][0]), 0, 0, 0
    while len(seen) < budget and stale < STALE_GENERATIONS:
        generation += 1
        if generation > HOPELESS_GENERATIONS and not any(e.in_reach for e in seen.values()):
            break
        if not scored[0][0].feasible and generation - last_gain > STUCK_GENERATIONS:
            break
        # scored is sorted: the smallest of three random ranks wins a tournament
        children = [arm for _, arm in scored[:ELITE]]
        while len(children) < POPULATION:
            a, b = (scored[int(min(rng.integers(len(scored), size=3)))][1] for _ in range(2))
            child = genes.cross(a, b)
            for _ in range(1 + int(rng.integers(2))):
                child = genes.mutate(child)
            children.append(child)
        before = len(seen)
        scored = run(children)
        stale = stale + 1 if len(seen) == before else 0
        if fitness(scored[0][0]) < best:
            best, last_gain = fitness(scored[0][0]), generation
    _polish(genes, seen, run, fitness, parse)


def _polish(
    genes: Genes,
    seen: dict[str, Evaluation],
    run: Callable[[list[Arm]], list[tuple[Evaluation, Arm]]],
    fitness: Fitness,
    parse: Callable[[str], Arm],
) -> None:
    starts = sorted((e for e in seen.values() if e.feasible), key=fitness)[:POLISH_STARTS]
    for current in starts:
        for _ in range(POLISH_ROUNDS):
            near = [
                a
                for a in genes.neighbours(parse(current.sequence))
                if format_sequence(a) not in seen
            ]
            if not near:
                break
            top = run(near)[0][0]
            if fitness(top) >= fitness(current):
                break
            current = top
