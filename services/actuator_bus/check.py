"""The check every trajectory passes before anything moves (docs/actuator-bus.md §Checks).

:func:`check_trajectory` interpolates the trajectory exactly as the bus will stream it (a
quintic Hermite through each pair of points, sampled at every cycle), and checks, vectorised
over the whole path:

- the model id and joint names; at most :data:`MAX_POINTS` points and :data:`MAX_DURATION_S`;
- every number finite; ``t`` strictly increasing; a duration > 0;
- the points: positions, velocities and accelerations within the limits;
- the start: within the start tolerance of the measured position, at rest;
- the end: at rest (``v`` and ``a`` zero);
- the streamed setpoints, i.e. what the drives receive: positions within the limits, and
  velocity, acceleration and jerk as the drives see them (first, second and third
  differences of consecutive setpoints over the cycle period, with the held setpoint before
  and after) within the limits.

The held setpoint is the bus's own (``q_held``), not the trajectory's first point: when they
differ (the servo's sag, or a client that starts ahead of the arm), the path begins with a
*start move*, a ruckig rest-to-rest motion under the limits from the held setpoint to the first
point, checked with the rest. So back-to-back trajectories cannot ratchet the setpoint past
the limits, however many there are.

It returns the setpoints as a :class:`StreamedPath`, which the bus then streams unchanged, so
what was checked is exactly what moves. A refusal is one :class:`TrajectoryRefused` naming the
point, the joint, the quantity, its value and its limit.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass
from operator import attrgetter
from typing import Any

import numpy as np
import ruckig
from numpy.typing import NDArray

from common.fabric.exceptions import MoirsError
from common.fabric.messages import Trajectory
from services.actuator_bus.limits import BusModel

__all__ = [
    "DEFAULT_START_TOLERANCE_RAD",
    "MAX_DURATION_S",
    "MAX_POINTS",
    "SLACK",
    "StreamedPath",
    "TrajectoryArrays",
    "TrajectoryRefused",
    "check_trajectory",
    "points_of",
    "trajectory_arrays",
]

#: how far a trajectory's first point may be from the measured position
DEFAULT_START_TOLERANCE_RAD = 0.05
#: caps: longer trajectories are refused before they are interpolated
MAX_POINTS = 50_000
MAX_DURATION_S = 600.0
#: rounding slack on the points (a planner's samples sit exactly on the limits)
_SLACK_REL, _SLACK_ABS = 1e-9, 1e-9
#: relative slack on velocity, acceleration and jerk of the streamed setpoints. At 100 Hz and
#: a planner's 10 ms points the samples are the planner's own and nothing exceeds; at a finer
#: cycle the quintic between two points of a jerk-limited profile overshoots by up to 0.002 %
#: in velocity, 0.5 % in acceleration and 19 % in jerk (bench/bench_actuator_bus.py measures
#: it on planned motions up to 500 Hz). Jerk is a smoothness limit, not a safety one.
SLACK = {"velocity": 1e-4, "acceleration": 1e-2, "jerk": 0.25}
#: "at rest" at the start and the end
_REST_V_RAD_S, _REST_A_RAD_S2 = 1e-4, 1e-3

Array = NDArray[np.float64]


class TrajectoryRefused(MoirsError):
    """A trajectory the bus will not execute; ``str`` is the reason put on ``bus/status``,
    ``detail`` the same as fields (``point``, ``t_s``, ``joint``, ``quantity``, ``value``,
    ``limit``, ``unit``) where the reason is about one number."""

    def __init__(self, reason: str, **detail: Any) -> None:
        super().__init__(reason)
        # JSON has no inf or NaN: such a value is named as text
        self.detail = {
            k: str(v) if isinstance(v, float) and not math.isfinite(v) else v
            for k, v in detail.items()
        }


@dataclass(frozen=True, slots=True)
class StreamedPath:
    """Setpoints at ``t = i * period_s`` (``i = 0..N``; the last at the duration) and the
    velocity and acceleration the drives see (backward differences), ``(N + 1, dof)``;
    the first ``start_cycles`` are the start move from the held setpoint."""

    period_s: float
    q: Array
    v: Array
    a: Array
    start_cycles: int = 0

    @property
    def duration_s(self) -> float:
        return (len(self.q) - 1) * self.period_s


@dataclass(frozen=True, slots=True)
class TrajectoryArrays:
    """A trajectory as arrays: ``t`` (m,) and ``q``, ``v``, ``a`` (m, dof), floats. What the
    decoder process sends back (:mod:`.decoder`), and what the check works on."""

    model_id: str
    joint_names: tuple[str, ...]
    t: Array
    q: Array
    v: Array
    a: Array


def points_of(trajectory: Trajectory | TrajectoryArrays) -> int:
    """How many points ``trajectory`` has."""
    if isinstance(trajectory, TrajectoryArrays):
        return len(trajectory.t)
    return len(trajectory.points)


def trajectory_arrays(trajectory: Trajectory) -> TrajectoryArrays:
    """The points of ``trajectory`` as arrays."""
    pts = trajectory.points
    n = len(trajectory.joint_names)
    m = len(pts)
    t = np.fromiter(map(attrgetter("t"), pts), dtype=float, count=m)
    # one pass over the points: the Python objects are the slow part, not the arithmetic
    flat = np.fromiter(
        itertools.chain.from_iterable(p.q + p.v + p.a for p in pts), dtype=float, count=m * 3 * n
    ).reshape(m, 3, n)
    return TrajectoryArrays(
        trajectory.model_id,
        tuple(trajectory.joint_names),
        t,
        flat[:, 0].copy(),  # contiguous: faster
        flat[:, 1].copy(),
        flat[:, 2].copy(),
    )


def _first(mask: NDArray[np.bool_]) -> tuple[int, int]:
    """(row, column) of the first True in row-major order (time first)."""
    flat = int(np.argmax(mask.ravel()))
    return divmod(flat, mask.shape[1])


def _quintic(
    t: Array, dt: Array, q: Array, v: Array, a: Array, times: Array, seg: NDArray[np.intp]
) -> Array:
    """Positions at ``times`` of the quintic Hermite through ``q``, ``v``, ``a`` at ``t``
    (segment ``seg`` each), in monomial form in s in [0, 1]: the polynomial the docs give."""
    h = dt[seg][:, None]
    s = (times - t[seg])[:, None] / h
    q0 = q[seg]
    dq = q[seg + 1] - q0
    v0, v1 = v[seg] * h, v[seg + 1] * h
    h2 = h * h
    a0, a1 = a[seg] * h2, a[seg + 1] * h2
    c3 = 10 * dq - 6 * v0 - 4 * v1 - 1.5 * a0 + 0.5 * a1
    c4 = -15 * dq + 8 * v0 + 7 * v1 + 1.5 * a0 - a1
    c5 = 6 * dq - 3 * v0 - 3 * v1 - 0.5 * a0 + 0.5 * a1
    out: Array = q0 + s * (v0 + s * (0.5 * a0 + s * (c3 + s * (c4 + s * c5))))
    return out


def _start_move(
    q_held: Array, q0: Array, vmax: Array, amax: Array, jmax: Array, period_s: float
) -> Array:
    """Samples ``0..K-1`` (at the cycles) of a ruckig rest-to-rest motion from ``q_held`` to
    ``q0`` under the limits, ``K`` the cycles it needs; sample 0 is ``q_held``. Finite
    differences of a jerk-limited profile are averages of its derivatives, so they stay within
    the same limits."""
    n = len(q0)
    inp = ruckig.InputParameter(n)
    inp.current_position = q_held.tolist()
    inp.target_position = q0.tolist()
    inp.max_velocity, inp.max_acceleration = vmax.tolist(), amax.tolist()
    inp.max_jerk = jmax.tolist()
    move = ruckig.Trajectory(n)
    result = ruckig.Ruckig(n).calculate(inp, move)
    if result not in (ruckig.Result.Working, ruckig.Result.Finished):
        raise TrajectoryRefused(
            f"no start move from the held setpoint {q_held.tolist()} to the first point "
            f"{q0.tolist()}: {result}"
        )
    cycles = max(1, math.ceil(move.duration / period_s - 1e-9))
    return np.array([move.at_time(min(i * period_s, move.duration))[0] for i in range(cycles)])


def check_trajectory(
    model: BusModel,
    trajectory: Trajectory | TrajectoryArrays,
    q_measured: Sequence[float] | Array,
    period_s: float,
    start_tolerance_rad: float = DEFAULT_START_TOLERANCE_RAD,
    q_held: Sequence[float] | Array | None = None,
) -> StreamedPath:
    """The setpoints the bus will stream for ``trajectory`` from its held setpoint ``q_held``
    (None: the first point), or raise :class:`TrajectoryRefused` naming the first reason not
    to execute it (see the module docstring)."""
    names = model.joint_names
    if trajectory.model_id != model.model_id:
        raise TrajectoryRefused(
            f"trajectory is for model {trajectory.model_id}, the current model is "
            f"{model.model_id} ({model.sequence}): re-plan"
        )
    if tuple(trajectory.joint_names) != names:
        raise TrajectoryRefused(
            f"trajectory joints {list(trajectory.joint_names)} are not the model's {list(names)}"
        )
    m = points_of(trajectory)
    if m > MAX_POINTS:
        raise TrajectoryRefused(
            f"trajectory has {m} points, over the cap of {MAX_POINTS}", value=m, limit=MAX_POINTS
        )
    if m < 2:
        raise TrajectoryRefused(
            f"trajectory has {m} point: it needs at least 2 and a duration > 0 s", value=m
        )
    if isinstance(trajectory, TrajectoryArrays):
        arrays = trajectory
    else:
        arrays = trajectory_arrays(trajectory)
    t, q, v, a = arrays.t, arrays.q, arrays.v, arrays.a
    lim = model.limits
    lower = np.array([x.lower_rad for x in lim])
    upper = np.array([x.upper_rad for x in lim])
    vmax = np.array([x.velocity_rad_s for x in lim])
    amax = np.array([x.acceleration_rad_s2 for x in lim])
    jmax = np.array([x.jerk_rad_s3 for x in lim])

    # -- numbers and times ------------------------------------------------------------------
    if not np.isfinite(t).all():
        k = int(np.argmin(np.isfinite(t)))
        raise TrajectoryRefused(
            f"point {k}: t={t[k]} s is not finite", point=k, quantity="t", value=float(t[k])
        )
    for quantity, values in (("q", q), ("v", v), ("a", a)):
        if np.isfinite(values.sum()):  # NaN and inf propagate: one cheap pass when all is well
            continue
        bad = ~np.isfinite(values)
        if bad.any():
            k, j = _first(bad)
            raise TrajectoryRefused(
                f"point {k} ({t[k]} s): {names[j]} {quantity}={values[k, j]} is not finite",
                point=k,
                t_s=float(t[k]),
                joint=names[j],
                quantity=quantity,
                value=str(values[k, j]),
            )
    dt = np.diff(t)
    if not (dt > 0).all():
        k = int(np.argmin(dt > 0)) + 1
        raise TrajectoryRefused(
            f"point {k}: t={t[k]} s is not after the previous t={t[k - 1]} s "
            f"(times must strictly increase)",
            point=k,
            quantity="t",
            value=float(t[k]),
            limit=float(t[k - 1]),
        )
    t = t - t[0]
    duration = float(t[-1])
    if duration > MAX_DURATION_S:
        raise TrajectoryRefused(
            f"trajectory lasts {duration:.1f} s, over the cap of {MAX_DURATION_S:g} s",
            quantity="duration",
            value=duration,
            limit=MAX_DURATION_S,
            unit="s",
        )

    def refuse(
        what: str,
        unit: str,
        values: Array,
        lo: Array,
        hi: Array,
        slack: Array,
        times: Array,
        point_of: NDArray[np.intp],
    ) -> None:
        """Refuse at the first sample outside ``[lo - slack, hi + slack]``, per joint. When
        all is well: two whole-array reductions against the tightest bounds (a column-wise
        reduction of an (N, 6) array is 30x slower), else two comparisons; the index search
        only for a refusal."""
        low_b, high_b = lo - slack, hi + slack
        if values.min() >= low_b.max() and values.max() <= high_b.min():
            return
        if (values >= low_b).all() and (values <= high_b).all():
            return
        low, high = values < low_b, values > high_b
        i, j = _first(low | high)
        k = int(point_of[i])
        value = float(values[i, j])
        if what != "position":  # a magnitude limit (velocity, acceleration, jerk)
            bound, word = float(hi[j]), "over its"
        else:
            bound, word = (
                (float(lo[j]), "under its lower") if low[i, j] else (float(hi[j]), "over its upper")
            )
        raise TrajectoryRefused(
            f"point {k} ({t[k]:.3f} s), at {times[i]:.3f} s: {names[j]} {what} "
            f"{value:.4f} {unit} {word} limit {bound:.4f} {unit}",
            point=k,
            t_s=float(times[i]),
            joint=names[j],
            quantity=what,
            value=value,
            limit=bound,
            unit=unit,
        )

    points = np.arange(m)
    # -- the points -------------------------------------------------------------------------
    slack_q = (upper - lower) * _SLACK_REL + _SLACK_ABS
    refuse("position", "rad", q, lower, upper, slack_q, t, points)
    refuse("velocity", "rad/s", v, -vmax, vmax, vmax * _SLACK_REL + _SLACK_ABS, t, points)
    slack_a = amax * _SLACK_REL + _SLACK_ABS
    refuse("acceleration", "rad/s²", a, -amax, amax, slack_a, t, points)
    # -- the start and the end --------------------------------------------------------------
    offset = q[0] - np.asarray(q_measured, dtype=float)
    j = int(np.argmax(np.abs(offset)))
    if not abs(offset[j]) <= start_tolerance_rad:
        raise TrajectoryRefused(
            f"trajectory starts {abs(offset[j]):.4f} rad from the measured position of "
            f"{names[j]} (tolerance {start_tolerance_rad} rad): re-plan from the current "
            f"joint states",
            point=0,
            t_s=0.0,
            joint=names[j],
            quantity="start offset",
            value=float(abs(offset[j])),
            limit=start_tolerance_rad,
            unit="rad",
        )
    for k, where in ((0, "start"), (m - 1, "end")):
        for what, values, bound, unit in (
            ("velocity", v, _REST_V_RAD_S, "rad/s"),
            ("acceleration", a, _REST_A_RAD_S2, "rad/s²"),
        ):
            j = int(np.argmax(np.abs(values[k])))
            if abs(values[k, j]) > bound:
                raise TrajectoryRefused(
                    f"point {k} ({t[k]:.3f} s): {names[j]} {what} {values[k, j]:.4f} {unit} at "
                    f"the {where}, over {bound:.4f} {unit}: a trajectory must {where} at rest",
                    point=k,
                    t_s=float(t[k]),
                    joint=names[j],
                    quantity=what,
                    value=float(values[k, j]),
                    limit=bound,
                    unit=unit,
                )

    # -- the streamed setpoints -------------------------------------------------------------
    steps = max(1, math.ceil(duration / period_s - 1e-9))
    times = np.minimum(np.arange(steps + 1) * period_s, duration)
    seg = np.clip(np.searchsorted(t, times, side="right") - 1, 0, m - 2)
    if m == steps + 1 and np.abs(t - times).max() < 1e-9:
        qs = q.copy()  # a point at every cycle (a planner's 10 ms at 100 Hz): no interpolation
    else:
        qs = _quintic(t, dt, q, v, a, times, seg)
    qs[-1] = q[-1]
    point_of = seg
    refuse("position", "rad", qs, lower, upper, slack_q, times, point_of)
    held = q[0] if q_held is None else np.asarray(q_held, dtype=float)
    if not (held.shape == q[0].shape and np.isfinite(held).all()):
        raise TrajectoryRefused(f"the bus holds no finite setpoint to start from ({held})")
    start_cycles = 0
    if np.abs(held - q[0]).max() > 1e-9:
        move = _start_move(held, q[0], vmax, amax, jmax, period_s)
        start_cycles = len(move)
        qs = np.concatenate([move, qs])
        times = np.concatenate([(np.arange(start_cycles) - start_cycles) * period_s, times])
        point_of = np.concatenate([np.zeros(start_cycles, dtype=np.intp), point_of])
        steps += start_cycles
    # What the drives see: the held setpoint before (twice: at rest) and after.
    stream = np.concatenate([qs[:1], qs[:1], qs, qs[-1:], qs[-1:]])
    vel = np.diff(stream, axis=0) / period_s  # row r: from sample r-2 to r-1
    acc = np.diff(vel, axis=0) / period_s
    jerk = np.diff(acc, axis=0) / period_s
    # row r of each difference is attributed to the sample it ends at
    for what, unit, diffs, dmax, lag in (
        ("velocity", "rad/s", vel, vmax, 1),
        ("acceleration", "rad/s²", acc, amax, 2),
        ("jerk", "rad/s³", jerk, jmax, 3),
    ):
        end = np.clip(np.arange(len(diffs)) + lag - 2, 0, steps)
        slack = dmax * SLACK[what] + _SLACK_ABS
        refuse(what, unit, diffs, -dmax, dmax, slack, times[end], point_of[end])
    return StreamedPath(period_s, qs, vel[1 : steps + 2], acc[: steps + 1], start_cycles)
