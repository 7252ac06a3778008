"""moirs design (issue 16): time to the first feasible and to the best arm in the farm cell,
the optimality gap against brute force on small inventories, and where the time goes.

    .venv/bin/python bench/bench_design.py [--quick] [--farm]

``--quick`` leaves out the full farm-cell inventory, ``--farm`` the optimality gap.
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # for tests.planner.test_design

from common.model.scene import farm_cell_scene, scene_targets
from common.model.sequence import parse_sequence
from design.evaluate import Target, Task
from design.inventory import parse_inventory, twist_choices
from design.search import SearchOptions, search


def farm(inventory: str) -> None:
    scene = farm_cell_scene()
    task = Task(scene, tuple(Target(n, p) for n, p in scene_targets(scene).items()))
    result = search(task, parse_inventory(inventory), SearchOptions(top=3))
    s = result.stats
    best = result.ranked[0] if result.ranked else None
    print(
        f"farm cell, {inventory}: best {best.evaluation.sequence if best else None}, key {best.key if best else None}"
    )
    print(f"  time to the first feasible arm: {s['first_feasible_s']:.1f} s (goal <= 10 s)")
    print(
        f"  time to the best arm: {s['best_s']:.1f} s (goal <= 60 s); search total {s['total_s']:.1f} s"
    )
    rate = s["evaluated"] / s["evaluate_s"]
    print(
        f"  {s['evaluated']} arms evaluated: {rate:.0f}/s per worker, {s['evaluated'] / s['total_s']:.0f}/s wall on {s['workers']} workers"
    )
    print(
        f"  time: evaluate {s['evaluate_s']:.1f} s of worker time, {s['toured']} tours {s['tour_s']:.1f} s ({s['tours_pruned']} pruned by the lower bound)"
    )
    for c in s["classes"]:
        print(f"    {c}")


def gap(inventory: str) -> None:
    """The search against the tests' brute force (every assembly of every order the rules
    allow, no pruning), over seeded random targets."""
    from common.fabric.messages import Scene
    from tests.planner.test_design import PIVOTS, PORTS, _brute_force, _canonical, _fk

    rng = np.random.default_rng(7)
    gaps = []
    makers = ("H1-L3(pivot=90)", "H1-L1(pivot=90)-L3(pivot=90)", "H2-L3(pivot=90)-L1(pivot=90)")
    for trial, maker in enumerate(makers):
        # A point an arm of the inventory reaches: the search has to find it, or a cheaper one.
        q = rng.uniform(-2.0, 2.0, parse_sequence(maker).dof)
        q[1] = rng.uniform(0.8, 1.6)  # up, away from the base and the floor
        point = _fk(maker, q.tolist())
        scene = Scene.from_dict(
            {"frame": "base_link", "obstacles": [], "targets": [{"name": "p", "position": point}]}
        )
        task = Task(scene, (Target("p", np.array(point)),), seed=trial)
        t0 = time.perf_counter()
        reference = sorted(
            {
                _canonical((r["modules"], r["mass"], r["duration"], r["sequence"]))
                for r in _brute_force(task, inventory)
            }
        )
        t_ref = time.perf_counter() - t0
        t0 = time.perf_counter()
        choices = twist_choices(pivots_deg=PIVOTS, ports_deg=PORTS)
        result = search(
            task, parse_inventory(inventory), SearchOptions(top=1, seed=trial, choices=choices)
        )
        t_search = time.perf_counter() - t0
        got = result.ranked[0].key if result.ranked else None
        best = reference[0] if reference else None
        g = (
            0.0
            if got == best
            else (float("inf") if got is None or best is None else got[2] - best[2])
        )
        gaps.append(g)
        print(
            f"  {inventory} trial {trial}: brute force {best} ({len(reference)} feasible, {t_ref:.1f} s), search {got} ({t_search:.1f} s), gap {g}"
        )
    print(f"optimality gap against exhaustive search, {inventory}: max {max(gaps)} (goal 0)")


if __name__ == "__main__":
    print(time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), "load", os.getloadavg())
    if "--farm" not in sys.argv:
        gap("H:1,L:2,links:1")
    farm("H:1,L:2,links:1")
    if "--quick" not in sys.argv:
        farm("H:3,L:3,links:3")
