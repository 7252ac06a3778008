"""The search: class by class, cheapest first; exhaustive in small classes, a GA in large ones.

Classes (:func:`design.enumerate.classes`) come in the order of their structural costs
(modules, then mass), so under the default objective the first class holding a feasible arm
holds the optimum, and a class whose cheapest possible key is worse than the K-th best arm
found is skipped whole. Within a class:

1. **Screen.** Every candidate (exhaustive: all of them, in :func:`design.enumerate.candidates`
   order, when the class holds at most ``exhaustive_limit``; else the individuals a genetic
   algorithm breeds, at most ``budget`` distinct ones) is evaluated: reach band, kinematic IK,
   collision, torque (:func:`design.evaluate.evaluate`). Feasible ones get a lower bound of
   their tour's duration (each leg at least the slowest joint's own time-optimal move).
2. **Tours.** Feasible candidates are toured (planned and timed) in order of their lower-bound
   keys, in fixed batches (in a GA class after every generation, so that the best is known
   early); one whose lower-bound key is worse than the K-th best real key is never toured.
   Pruning compares keys that end in the sequence string, so it never drops a candidate
   that would rank in the top K, and ties break the same way every time.

Determinism: every evaluation is a pure function of the candidate and the task (seeds from
:func:`design.evaluate.candidate_seed`); batches and the GA's generations are formed before
they are evaluated and their results read in order, so the answer is the same for any number
of worker processes. Budgets are counts of evaluations, never seconds.

The GA (one per large class) is :func:`design.ga.evolve`; its fitness here: feasible before
infeasible; among feasible the objective key with the tour's lower bound; among infeasible,
more targets reached, more in reach, fewer out of reach, less distance short.
"""

from __future__ import annotations

import contextlib
import itertools
import multiprocessing
import os
import signal
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any

from common.model.sequence import Sequence as Arm
from common.model.sequence import format_sequence, parse_sequence
from design.enumerate import DesignClass, candidates, class_size, classes
from design.evaluate import Evaluation, Task, TourResult, evaluate, tour, warm_up
from design.ga import Genes, evolve
from design.inventory import Inventory, TwistChoices, twist_choices
from design.reach import class_out_of_reach

__all__ = [
    "OBJECTIVES",
    "Ranked",
    "SearchOptions",
    "SearchResult",
    "parse_objective",
    "search",
]

#: the cost terms, in the default lexicographic order
OBJECTIVES = ("modules", "mass", "duration")
#: candidates per parallel batch, and feasible candidates toured per batch (fixed sizes:
#: pruning between batches must not depend on the number of workers)
BATCH = 64
TOUR_BATCH = 4

#: ``progress(label, done, total, note)``: ``done`` of ``total`` candidates of the class
#: ``label``; ``note`` counts every evaluation so far and names the best arm yet
Progress = Callable[[str, int, int, str], None]


def parse_objective(text: str) -> tuple[str, ...]:
    """``duration,mass`` -> ('duration', 'mass', 'modules'): named terms first, then the rest."""
    from design.inventory import InventoryError

    names = [t.strip() for t in text.split(",") if t.strip()]
    bad = [n for n in names if n not in OBJECTIVES]
    if bad or len(set(names)) != len(names) or not names:
        raise InventoryError(
            f"objective {text!r}: expected distinct terms from {', '.join(OBJECTIVES)}"
        )
    return (*names, *(o for o in OBJECTIVES if o not in names))


@dataclass(frozen=True)
class SearchOptions:
    top: int = 3
    seed: int = 0
    workers: int | None = None  # None: every core
    objective: tuple[str, ...] = OBJECTIVES
    exhaustive_limit: int = 2000
    budget: int = 2000
    choices: TwistChoices = field(default_factory=twist_choices)
    method: str = "auto"  # auto, exhaustive or ga
    progress: Progress | None = None


@dataclass(frozen=True)
class Ranked:
    evaluation: Evaluation
    tour: TourResult
    key: tuple[Any, ...]


@dataclass
class SearchResult:
    ranked: list[Ranked]
    best_infeasible: Evaluation | None
    stats: dict[str, Any]

    @property
    def feasible(self) -> bool:
        return bool(self.ranked)


def _values(ev: Evaluation, duration: float, objective: Sequence[str]) -> tuple[Any, ...]:
    terms = {"modules": ev.modules, "mass": round(ev.mass_kg, 9), "duration": duration}
    return (*(terms[o] for o in objective), ev.sequence)


def _class_key(cls: DesignClass, objective: Sequence[str]) -> tuple[Any, ...]:
    terms = {"modules": cls.modules, "mass": round(cls.mass_kg, 9), "duration": 0.0}
    return (*(terms[o] for o in objective), "")


def _infeasible_key(ev: Evaluation) -> tuple[Any, ...]:
    # Reached, then in reach (a collision or a torque may be designed away, a distance not).
    out_of_reach = sum(t.reason == "out of reach" for t in ev.targets)
    return (
        not ev.home_ok,
        -ev.reached,
        -ev.in_reach,
        out_of_reach,
        ev.miss_m,
        ev.modules,
        ev.mass_kg,
        ev.sequence,
    )


# -- workers --------------------------------------------------------------------------------
_TASK: Task | None = None


def _init(task: Task) -> None:
    global _TASK
    _TASK = task


def _init_worker(task: Task) -> None:
    # Ctrl-C reaches the whole process group: the parent stops the pool, a worker says nothing
    # (no KeyboardInterrupt traceback per worker).
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _init(task)


def _evaluate_one(item: tuple[str, bool]) -> tuple[Evaluation, float]:
    assert _TASK is not None
    t0 = time.perf_counter()
    ev = evaluate(parse_sequence(item[0], _TASK.catalogue), _TASK, fail_fast=item[1])
    return ev, time.perf_counter() - t0


def _tour_one(ev: Evaluation) -> tuple[TourResult, float]:
    assert _TASK is not None
    t0 = time.perf_counter()
    return tour(ev, _TASK), time.perf_counter() - t0


class _Runner:
    """Maps work over a process pool (forked, so warm caches carry over) or in-process."""

    def __init__(self, task: Task, workers: int) -> None:
        _init(task)
        self.pool = None
        if workers > 1:
            self.pool = multiprocessing.get_context("fork").Pool(workers, _init_worker, (task,))

    def map(self, fn: Callable[[Any], Any], items: list[Any]) -> list[Any]:
        if self.pool is None:
            return [fn(i) for i in items]
        return self.pool.map(fn, items, chunksize=max(1, len(items) // 8))

    def close(self, abort: bool = False) -> None:
        """Wait for the workers; with ``abort`` (an error, Ctrl-C), end them first."""
        if self.pool is not None:
            if abort:
                self.pool.terminate()
            else:
                self.pool.close()
            self.pool.join()
            self.pool = None


# -- the search -----------------------------------------------------------------------------
@dataclass
class _State:
    task: Task
    options: SearchOptions
    runner: _Runner
    t0: float
    ranked: list[Ranked] = field(default_factory=list)
    cache: dict[str, Evaluation] = field(default_factory=dict)
    best_infeasible: Evaluation | None = None
    stats: dict[str, Any] = field(default_factory=dict)
    twists: int | None = None  # the inventory's twist cap
    decided: set[str] = field(default_factory=set)  # arms toured or pruned

    def kth_key(self) -> tuple[Any, ...] | None:
        k = self.options.top
        return self.ranked[k - 1].key if len(self.ranked) >= k else None

    def evaluate(self, texts: list[str], fail_fast: bool) -> list[Evaluation]:
        todo = [t for t in dict.fromkeys(texts) if t not in self.cache]
        for ev, seconds in self.runner.map(_evaluate_one, [(t, fail_fast) for t in todo]):
            self.cache[ev.sequence] = ev
            self.stats["evaluated"] += 1
            self.stats["evaluate_s"] += seconds
            if ev.feasible and self.stats["first_feasible_s"] is None:
                self.stats["first_feasible_s"] = time.perf_counter() - self.t0
            if not ev.feasible and (
                self.best_infeasible is None
                or _infeasible_key(ev) < _infeasible_key(self.best_infeasible)
            ):
                self.best_infeasible = ev
        return [self.cache[t] for t in texts]

    def tours(self, feasible: list[Evaluation]) -> None:
        objective = self.options.objective
        # An arm is decided once toured or pruned: the K-th best key only ever improves, so
        # a pruned arm stays pruned.
        order = sorted(
            {e.sequence: e for e in feasible if e.sequence not in self.decided}.values(),
            key=lambda e: _values(e, e.duration_lb_s, objective),
        )
        self.decided.update(e.sequence for e in order)
        for start in range(0, len(order), TOUR_BATCH):
            kth = self.kth_key()
            batch = [
                e
                for e in order[start : start + TOUR_BATCH]
                if kth is None or _values(e, e.duration_lb_s, objective) < kth
            ]
            self.stats["tours_pruned"] += min(TOUR_BATCH, len(order) - start) - len(batch)
            if not batch:
                # Sorted by lower-bound key: the rest are pruned as well.
                self.stats["tours_pruned"] += max(0, len(order) - start - TOUR_BATCH)
                break
            for ev, (result, seconds) in zip(batch, self.runner.map(_tour_one, batch), strict=True):
                self.stats["toured"] += 1
                self.stats["tour_s"] += seconds
                if result.duration_s is None:
                    self.stats["tour_failed"] += 1
                    continue
                key = _values(ev, result.duration_s, objective)
                if kth is None or key < kth or len(self.ranked) < self.options.top:
                    before = self.ranked[0].key if self.ranked else None
                    self.ranked.append(Ranked(ev, result, key))
                    self.ranked.sort(key=lambda r: r.key)
                    del self.ranked[self.options.top :]
                    if before is None or self.ranked[0].key < before:
                        self.stats["best_s"] = time.perf_counter() - self.t0


def _progress(state: _State, label: str, done: int, total: int) -> None:
    if state.options.progress is not None:
        note = f"{state.stats['evaluated']} arms evaluated in all"
        if state.ranked:
            top = state.ranked[0]
            note += (
                f", best so far {top.evaluation.sequence} ({top.evaluation.modules} modules, "
                f"{top.evaluation.mass_kg:.2f} kg, tour {top.tour.duration_s or 0.0:.2f} s)"
            )
        state.options.progress(label, done, total, note)


def _exhaustive(state: _State, cls: DesignClass, label: str, total: int) -> list[Evaluation]:
    fail_fast = bool(state.ranked)
    it: Iterator[Arm] = candidates(
        cls, state.options.choices, state.task.position_only, state.twists
    )
    out: list[Evaluation] = []
    done = 0
    while batch := [format_sequence(s) for s in itertools.islice(it, BATCH)]:
        out += state.evaluate(batch, fail_fast)
        done += len(batch)
        _progress(state, label, done, total)
    return out


def _ga_fitness(ev: Evaluation, objective: Sequence[str]) -> tuple[Any, ...]:
    if ev.feasible:
        return (0, *_values(ev, ev.duration_lb_s, objective))
    return (1, *_infeasible_key(ev))


def _ga(state: _State, cls: DesignClass, label: str, size: int) -> list[Evaluation]:
    opts, task = state.options, state.task
    seen: dict[str, Evaluation] = {}

    def score(arms: list[Arm]) -> list[Evaluation]:
        evs = state.evaluate([format_sequence(a) for a in arms], fail_fast=True)
        seen.update((e.sequence, e) for e in evs)
        # Tour promising arms as they come, so that the best is known early; the result is
        # the same as touring them all at the end (the pruning is safe either way).
        state.tours([e for e in evs if e.feasible])
        _progress(state, label, min(len(seen), opts.budget), opts.budget)
        return evs

    genes = Genes(cls, opts.choices, task.position_only, state.twists, task.catalogue)
    evolve(
        genes,
        score,
        lambda e: _ga_fitness(e, opts.objective),
        budget=opts.budget,
        seed=f"{opts.seed}:{cls}",  # the class itself: searched alike in any inventory
        parse=lambda text: parse_sequence(text, task.catalogue),
    )
    return list(seen.values())


def _search_class(
    state: _State, inventory: Inventory, cls: DesignClass, index: int, n_classes: int
) -> None:
    """Screen one class (exhaustive or GA), then tour its feasible arms."""
    opts, task = state.options, state.task
    size = class_size(cls, opts.choices, task.position_only, inventory.twists, task.catalogue)
    method = opts.method
    if method == "auto":
        method = "exhaustive" if size <= opts.exhaustive_limit else "ga"
    label = f"class {index + 1}/{n_classes} {cls} ({method})"
    _progress(state, label, 0, size if method == "exhaustive" else opts.budget)
    before = state.stats["evaluated"]
    search_class = _exhaustive if method == "exhaustive" else _ga
    evs = search_class(state, cls, label, size)
    feasible = [e for e in evs if e.feasible]
    state.tours(feasible)
    state.stats["classes"].append(
        {
            "class": str(cls),
            "modules": cls.modules,
            "mass_kg": round(cls.mass_kg, 4),
            "size": size,
            "method": method,
            "evaluated": state.stats["evaluated"] - before,
            "feasible": len(feasible),
        }
    )


def search(task: Task, inventory: Inventory, options: SearchOptions | None = None) -> SearchResult:
    """Rank the inventory's assemblies for the task (see the module docstring)."""
    opts = options or SearchOptions()
    workers = opts.workers or os.cpu_count() or 1
    t0 = time.perf_counter()
    if workers > 1:
        warm_up(task)
    runner = _Runner(task, workers)
    state = _State(task, opts, runner, t0)
    state.twists = inventory.twists
    state.stats.update(
        evaluated=0,
        evaluate_s=0.0,
        toured=0,
        tour_s=0.0,
        tour_failed=0,
        tours_pruned=0,
        first_feasible_s=None,
        best_s=None,
        workers=workers,
        classes=[],
    )
    try:
        all_classes = classes(inventory, task.catalogue)
        out_of_reach: list[tuple[int, DesignClass]] = []
        for index, cls in enumerate(all_classes):
            kth = state.kth_key()
            if kth is not None and _class_key(cls, opts.objective) > kth:
                state.stats["classes"].append({"class": str(cls), "method": "skipped"})
                continue
            short_m = class_out_of_reach(
                cls, [t.position_m for t in task.targets], opts.choices.pivots_deg, task.catalogue
            )
            if short_m > 0:
                state.stats["classes"].append(
                    {"class": str(cls), "method": f"out of reach by >= {1000 * short_m:.0f} mm"}
                )
                out_of_reach.append((index, cls))
                continue
            _search_class(state, inventory, cls, index, len(all_classes))
        if not state.ranked:
            # No arm is feasible: the classes skipped as too short may still hold the arm that
            # comes closest, which the report names.
            for index, cls in out_of_reach:
                _search_class(state, inventory, cls, index, len(all_classes))
    except BaseException:
        with contextlib.suppress(Exception):
            runner.close(abort=True)
        raise
    runner.close()
    best_infeasible = None
    if not state.ranked and state.best_infeasible is not None:
        # Its full story: every target checked, none skipped.
        best_infeasible = evaluate(
            parse_sequence(state.best_infeasible.sequence, task.catalogue), task
        )
    state.stats["total_s"] = time.perf_counter() - t0
    return SearchResult(state.ranked, best_infeasible, state.stats)
