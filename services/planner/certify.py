"""The certified motion check's bisection, compiled (numba), with coal's exact distances on call.

:meth:`services.planner.collision.CollisionChecker.polyline_valid` certifies a joint-space
polyline by bisection on ``x``, the bound on how far any point of the arm has moved: an
interval between two checked states with margins ``c0, c1 > 0`` is free when ``c0 + c1``
covers its length, or when it is at most ``step_m`` long; other intervals are halved. In
Python that loop cost more than the bounds it evaluates (a dozen numpy calls per level, a
few levels per motion, a dozen motions per plan). Here one compiled call runs it: the
coarse states first (the probes, then the rest), then the intervals level by level (a FIFO
queue: the same states, in the same order, as the level-wise numpy version).

A state whose bound is below ``refine_below_m`` needs coal's exact distances, which only
Python can call: the kernel then stops with :data:`NEED_EXACT`, the state in ``q_out`` and
its pair bounds in ``row_out``, and its progress in ``istate``/``fstate``/``queue``; the
caller computes the clearance, puts it in ``fstate[EXACT]`` and calls again to go on. The
verdict is the Python version's: the same tree of intervals, the same tests.
"""

from __future__ import annotations

import functools

import numpy as np
from numpy.typing import NDArray

from common.model.algorithm.jit import njit
from services.planner.bounds import margin_bounds

__all__ = [
    "EXACT",
    "INVALID",
    "NEED_EXACT",
    "QUEUE_FULL",
    "VALID",
    "certify",
    "coarse_states",
    "queue_rows",
]

_Array = NDArray[np.float64]
_Ints = NDArray[np.int64]

VALID, INVALID, NEED_EXACT, QUEUE_FULL = 0, 1, 2, 3
# istate: phase (0 coarse, 1 bisection), next coarse index, queue head, queue tail, waiting
_PHASE, _NEXT, _HEAD, _TAIL, _WAITING = 0, 1, 2, 3, 4
# fstate: the interval being split (lo, hi, c_lo, c_hi), and the exact clearance handed back
_LO, _HI, _C_LO, _C_HI, EXACT = 0, 1, 2, 3, 4


def queue_rows(length: float, step_m: float, coarse: int) -> int:
    """Rows the interval queue needs: every interval is queued once, and the tree has at
    most two intervals per ``step_m`` of length at its deepest level."""
    return int(4 * (length / step_m + coarse) + 16)


@functools.cache
def coarse_states(n: int) -> tuple[_Array, _Ints]:
    """The first ``n`` states of a motion check, as fractions of its length, and the order
    to check them in: a few inner ones first (every fourth, from the third), as a motion
    through an obstacle usually fails there and the ends are mostly states known free."""
    order = np.arange(n)
    if n > 4:
        order = np.concatenate([order[2::4], np.delete(order, np.s_[2::4])])
    return np.linspace(0.0, 1.0, n), order


@njit(cache=True, nogil=True)
def _state(points: _Array, travelled: _Array, x: float, q: _Array) -> None:
    """The polyline's state at ``x`` (linear in ``x`` along each segment) into ``q``."""
    last = travelled.size - 1
    if x >= travelled[last]:
        q[:] = points[last]
        return
    k = min(max(int(np.searchsorted(travelled, x, side="right")) - 1, 0), last - 1)
    span = travelled[k + 1] - travelled[k]
    u = 0.0 if span <= 0.0 else (x - travelled[k]) / span
    for j in range(q.size):
        q[j] = points[k, j] + u * (points[k + 1, j] - points[k, j])


@njit(cache=True, nogil=True)
def certify(
    points: _Array,
    travelled: _Array,
    step_m: float,
    coarse_x: _Array,
    coarse_order: _Ints,
    coarse_c: _Array,
    model: tuple,
    padding: _Array,
    tight_below_m: float,
    refine_below_m: float,
    queue: _Array,
    istate: _Ints,
    fstate: _Array,
    q_out: _Array,
    row_out: _Array,
) -> int:
    """Run (or go on with) the bisection of the polyline ``points`` (V, nq), parametrized by
    ``travelled`` (V,), ``model`` as :func:`services.planner.bounds.margin_bounds` takes it;
    returns :data:`VALID`, :data:`INVALID` or :data:`NEED_EXACT`
    (:data:`QUEUE_FULL` only if ``queue`` has fewer rows than :func:`queue_rows`)."""
    q2 = q_out.reshape(1, -1)
    row2 = row_out.reshape(1, -1)
    n_coarse = coarse_x.size
    while True:
        if istate[_WAITING] == 1:
            istate[_WAITING] = 0
            c = fstate[EXACT]
        else:
            # The next state to evaluate.
            if istate[_PHASE] == 0:
                if istate[_NEXT] < n_coarse:
                    x = coarse_x[coarse_order[istate[_NEXT]]]
                else:
                    # Every coarse state is free: their intervals start the bisection.
                    istate[_PHASE] = 1
                    tail = istate[_TAIL]
                    for i in range(n_coarse - 1):
                        queue[tail, 0], queue[tail, 1] = coarse_x[i], coarse_x[i + 1]
                        queue[tail, 2], queue[tail, 3] = coarse_c[i], coarse_c[i + 1]
                        tail += 1
                    istate[_TAIL] = tail
                    continue
            else:
                found = False
                while istate[_HEAD] < istate[_TAIL]:
                    head = istate[_HEAD]
                    istate[_HEAD] = head + 1
                    lo, hi, c_lo, c_hi = (
                        queue[head, 0],
                        queue[head, 1],
                        queue[head, 2],
                        queue[head, 3],
                    )
                    if c_lo + c_hi < hi - lo and hi - lo > step_m:
                        fstate[_LO], fstate[_HI], fstate[_C_LO], fstate[_C_HI] = lo, hi, c_lo, c_hi
                        found = True
                        break
                if not found:
                    return VALID
                x = (fstate[_LO] + fstate[_HI]) / 2
            _state(points, travelled, x, q_out)
            margin_bounds(q2, model, padding, tight_below_m, row2)
            c = np.inf
            for k in range(row_out.size):
                c = min(c, row_out[k])
            if c < refine_below_m:
                istate[_WAITING] = 1
                return NEED_EXACT
        # The state's clearance is known: c.
        if c <= 0.0:
            return INVALID
        if istate[_PHASE] == 0:
            coarse_c[coarse_order[istate[_NEXT]]] = c
            istate[_NEXT] += 1
        else:
            lo, hi, c_lo, c_hi = fstate[_LO], fstate[_HI], fstate[_C_LO], fstate[_C_HI]
            mid = (lo + hi) / 2
            tail = istate[_TAIL]
            if tail + 2 > queue.shape[0]:
                return QUEUE_FULL  # the caller sized the queue too small: a bug
            queue[tail, 0], queue[tail, 1], queue[tail, 2], queue[tail, 3] = lo, mid, c_lo, c
            queue[tail + 1, 0], queue[tail + 1, 1] = mid, hi
            queue[tail + 1, 2], queue[tail + 1, 3] = c, c_hi
            istate[_TAIL] = tail + 2
