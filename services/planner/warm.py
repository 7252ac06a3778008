"""The planner's compiled loops, compiled once per machine and loaded once per process.

The planner service calls :func:`warm_up` when it starts, before it has a model, so that a
model that arrives later is ready in the time it takes to build it (tens of milliseconds),
not in the time numba takes to load its cache (0.3-1.5 s) or to compile (20-60 s on a fresh
clone; once per machine, under the lock of :mod:`common.model.algorithm.jit`).

``python -m services.planner.warm`` does the same once, e.g. after installing: it prints
where the cache is and how long each step took.
"""

from __future__ import annotations

import sys
import time

import numpy as np

from common.model.algorithm import batch, ik_loop
from common.model.algorithm.ik import PoseGoal, solve_ik
from common.model.algorithm.jit import cache_dir, compile_once, is_cached
from services.planner import bounds, certify, timing
from services.planner.collision import CollisionChecker
from services.planner.model import PlanningModel, model_from_sequence

__all__ = ["DISPATCHERS", "WARM_UP_ARM", "warm_up"]

#: every compiled entry point of the planner (their callees are compiled into them)
DISPATCHERS = (
    bounds.margin_bounds,
    certify.certify,
    ik_loop.attempts,
    batch._rnea_loop,
    timing._integrate,
)
#: the smallest arm with a collision model: any arm gives the same compiled signatures
WARM_UP_ARM = "H1-L1"


def _exercise(pm: PlanningModel) -> None:
    checker = CollisionChecker(pm)
    q = np.clip(np.zeros(pm.nq), pm.limits.lower_rad, pm.limits.upper_rad)
    checker.clearances(q[None])
    checker.motion_valid(q, np.clip(q + 0.5, pm.limits.lower_rad, pm.limits.upper_rad))
    solve_ik(pm.model, PoseGoal(np.zeros(3)), q_seed=q, max_attempts=1)
    batch.batch_rnea(batch.chain_arrays(pm.model), q[None], q[None], q[None])
    timing.time_path(pm, np.array([q, np.clip(q + 0.1, pm.limits.lower_rad, pm.limits.upper_rad)]))


def warm_up(pm: PlanningModel | None = None) -> float:
    """Compile (once per machine) or load (once per process) the IK, collision and RNEA loops.

    Returns the seconds spent waiting for another process's compilation. Without ``pm``, a
    second call in the same process (a warm spare's service, which warmed before its turn)
    returns at once."""
    global _warmed
    if pm is None and _warmed:
        return 0.0
    model = pm if pm is not None else model_from_sequence(WARM_UP_ARM)
    waited = compile_once(DISPATCHERS, lambda: _exercise(model))
    _warmed = True
    return waited


#: warm_up() has run in this process
_warmed = False


def main() -> int:
    cached = all(is_cached(d) for d in DISPATCHERS)
    t0 = time.perf_counter()
    waited = warm_up()
    took = time.perf_counter() - t0
    # numba's own counts: a miss is a compilation in this process, a hit a load from disk.
    misses = sum(sum(d.stats.cache_misses.values()) for d in DISPATCHERS)
    hits = sum(sum(d.stats.cache_hits.values()) for d in DISPATCHERS)
    print(
        f"numba cache {cache_dir()} ({'found' if cached else 'empty'} at start): "
        f"{misses} compiled, {hits} loaded, in {took:.2f} s (waited {waited:.2f} s for the lock)"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
