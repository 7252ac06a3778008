"""Timing a joint-space path: jerk-limited, without stopping at every waypoint, torque-checked.

ruckig's community edition times one motion between two full states (position, velocity,
acceleration), time-optimally under per-joint velocity, acceleration and jerk limits; it
cannot pass through intermediate waypoints. So the path is timed as a chain of ruckig
segments, one per path segment, whose boundary states carry *blend velocities*:

1. Each segment gets a rest-to-rest duration ``T_k`` (ruckig, phase-synchronized: a
   straight line in joint space).
2. At an interior waypoint, joint j keeps moving when it moves the same way on both sides:
   its velocity is the smaller of the two segments' mean velocities ``dq/T``, capped by the
   velocity limit and by ``sqrt(a_max |dq|)`` on either side (room to brake). A joint that
   turns round stops there. Durations and velocities are refined twice with the new
   boundary states.
3. Segments between two resting waypoints are exact straight lines (phase sync), i.e. the
   checked path. Segments with a moving end deviate from the polyline by a blend; each
   such segment is checked for joint limits (ruckig's position extrema) and collisions
   (the collision checker's certified polyline check on 5 ms samples; a run of consecutive
   moving segments in one check, segment by segment only if it fails). A failing segment
   gets both its ends stopped and its neighbours re-timed, until all pass; in the worst
   case every waypoint stops and the trajectory is the checked polyline.

Then the RNEA (:func:`common.model.algorithm.batch.batch_rnea`, pinocchio's recursion over
all samples in one compiled call) gives the torques along the sampled trajectory, with the
payload as a point mass at the tool frame. Slowing a trajectory down by ``k`` (``t -> k t``)
leaves the gravity torque and divides the rest by ``k²``, so the smallest ``k`` that brings
every joint under ``torque_limit_ratio`` times its peak torque is computed exactly. If
gravity alone is over the limit, no timing helps and the plan is refused.
"""

from __future__ import annotations

import itertools
import math
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin
from numpy.typing import NDArray
from ruckig import InputParameter, Result, Ruckig, Synchronization, Trajectory

from common.fabric.exceptions import PlanningError
from common.model.algorithm.batch import ChainArrays, batch_rnea, chain_arrays
from common.model.algorithm.jit import njit
from services.planner.collision import CollisionChecker
from services.planner.model import JointLimits, PlanningModel

__all__ = ["TimedTrajectory", "blend_velocities", "payload_model", "time_path"]

_Array = NDArray[np.float64]
#: sampling period of the collision check of blended segments, s
CHECK_DT_S = 0.005


@dataclass(frozen=True)
class TimedTrajectory:
    """Samples at ``t_s`` (s from the start) of q (rad), v (rad/s), a (rad/s²), tau (N·m)."""

    t_s: _Array
    q: _Array
    v: _Array
    a: _Array
    tau_nm: _Array
    duration_s: float
    time_scale: float
    max_torque_ratio: float
    stops: int
    stats: dict[str, float] = field(default_factory=dict)


def _ruckig_segment(
    limits: JointLimits, p0: _Array, v0: _Array, p1: _Array, v1: _Array
) -> Trajectory:
    n = p0.size
    inp = InputParameter(n)
    inp.current_position, inp.current_velocity = p0.tolist(), v0.tolist()
    inp.current_acceleration = [0.0] * n
    inp.target_position, inp.target_velocity = p1.tolist(), v1.tolist()
    inp.target_acceleration = [0.0] * n
    inp.max_velocity = limits.velocity_rad_s.tolist()
    inp.max_acceleration = limits.acceleration_rad_s2.tolist()
    inp.max_jerk = limits.jerk_rad_s3.tolist()
    inp.synchronization = Synchronization.Phase  # straight lines whenever possible
    traj = Trajectory(n)
    result = Ruckig(n).calculate(inp, traj)
    if result not in (Result.Working, Result.Finished):
        raise PlanningError("internal", f"ruckig could not time a segment: {result}")
    return traj


def blend_velocities(waypoints: _Array, limits: JointLimits, durations_s: _Array) -> _Array:
    """Velocities at the waypoints (zero at both ends) for segment durations ``durations_s``."""
    delta = np.diff(waypoints, axis=0)
    mean = delta / np.maximum(durations_s, 1e-9)[:, None]
    v = np.zeros_like(waypoints)
    if len(waypoints) < 3:
        return v
    before, after = mean[:-1], mean[1:]
    same_way = np.sign(before) * np.sign(after) > 0
    speed = np.minimum(np.abs(before), np.abs(after))
    room = np.sqrt(limits.acceleration_rad_s2 * np.minimum(np.abs(delta[:-1]), np.abs(delta[1:])))
    speed = np.minimum(np.minimum(speed, limits.velocity_rad_s), room)
    v[1:-1] = np.where(same_way, np.sign(after) * speed, 0.0)
    return v


def _segments(waypoints: _Array, v: _Array, limits: JointLimits) -> list[Trajectory]:
    return [
        _ruckig_segment(limits, waypoints[k], v[k], waypoints[k + 1], v[k + 1])
        for k in range(len(waypoints) - 1)
    ]


def _within_limits(traj: Trajectory, limits: JointLimits) -> bool:
    return all(
        e.min >= limits.lower_rad[j] - 1e-9 and e.max <= limits.upper_rad[j] + 1e-9
        for j, e in enumerate(traj.position_extrema)
    )


def _evaluate(traj: Trajectory, t_s: _Array) -> tuple[_Array, _Array, _Array]:
    """Position, velocity and acceleration (M, n) of one ruckig trajectory at the times
    ``t_s`` (M,), s from its start: ruckig's own ``at_time``, over arrays.

    A profile is 7 phases of constant jerk; ruckig integrates from the state at the start of
    the phase a time falls in (``upper_bound`` on the phase ends), and past the last phase it
    holds the final acceleration. One compiled loop over all samples and joints instead of
    one binding call per sample (hundreds per plan); ``tests/planner/test_planner_kernels.py``
    holds the two equal. A
    profile with a brake or acceleration pre-trajectory (a start outside the limits, which
    the planner never asks for) takes ``at_time``.
    """
    (profiles,) = traj.profiles  # one section: no intermediate waypoints
    if any(p.brake.duration > 0.0 or p.accel.duration > 0.0 for p in profiles):
        rows = np.array([traj.at_time(float(t)) for t in t_s]).reshape(t_s.size, 3, -1)
        return rows[:, 0], rows[:, 1], rows[:, 2]
    # Per joint: the 7 phase ends, then the jerk, position, velocity and acceleration at
    # the start of each phase (and past the last: its end state, no jerk).
    table = np.array([[*itertools.accumulate(p.t), *p.j, 0.0, *p.p, *p.v, *p.a] for p in profiles])
    shape = (t_s.size, len(profiles))
    q, v, a = np.empty(shape), np.empty(shape), np.empty(shape)
    _integrate(table, np.ascontiguousarray(t_s, dtype=float), q, v, a)
    return q, v, a


@njit(cache=True, nogil=True)
def _integrate(table: _Array, t_s: _Array, q: _Array, v: _Array, a: _Array) -> None:
    """Constant-jerk integration from each phase's start state (rows of ``table``, as built
    by :func:`_evaluate`) at every time of ``t_s``."""
    for dof in range(table.shape[0]):
        row = table[dof]
        for i in range(t_s.size):
            t = t_s[i]
            phase = 0
            while phase < 7 and t >= row[phase]:  # ruckig's upper_bound on the phase ends
                phase += 1
            dt = t - (0.0 if phase == 0 else row[phase - 1])
            jerk, p0, v0, a0 = row[7 + phase], row[15 + phase], row[23 + phase], row[31 + phase]
            q[i, dof] = p0 + dt * (v0 + dt * (a0 / 2.0 + dt * jerk / 6.0))
            v[i, dof] = v0 + dt * (a0 + dt * jerk / 2.0)
            a[i, dof] = a0 + dt * jerk


def _samples(traj: Trajectory) -> _Array:
    # Sampled every CHECK_DT_S and checked as a polyline: chords at 5 ms stray from the curve
    # by micrometres, far inside the padding.
    times = np.append(np.arange(0.0, traj.duration, CHECK_DT_S), traj.duration)
    return _evaluate(traj, times)[0]


def _first_bad(
    segments: list[Trajectory],
    run: list[int],
    limits: JointLimits,
    checker: CollisionChecker | None,
) -> int | None:
    """The first of the consecutive segments ``run`` outside the limits or in collision."""
    for k in run:
        if not _within_limits(segments[k], limits):
            return k
    if checker is None:
        return None
    pieces = [_samples(segments[k]) for k in run]
    # Consecutive segments meet at their waypoints: one polyline check covers the run, and
    # only a run that fails is checked segment by segment to find the culprit.
    if len(run) > 1 and checker.polyline_valid(
        np.concatenate([p[:-1] for p in pieces] + [pieces[-1][-1:]])
    ):
        return None
    for k, piece in zip(run, pieces, strict=True):
        if not checker.polyline_valid(piece):
            return k
    return None


def _runs(indices: list[int]) -> list[list[int]]:
    """Consecutive runs of sorted indices: [1, 2, 4] -> [[1, 2], [4]]."""
    runs: list[list[int]] = []
    for k in indices:
        if runs and runs[-1][-1] == k - 1:
            runs[-1].append(k)
        else:
            runs.append([k])
    return runs


def _blend(
    waypoints: _Array,
    limits: JointLimits,
    checker: CollisionChecker | None,
    rest_at: tuple[int, ...] = (),
) -> tuple[list[Trajectory], int]:
    """Chained segments with blend velocities, every moving segment checked; and #stops.
    The waypoints ``rest_at`` are stops whatever their neighbours."""
    zero = np.zeros_like(waypoints)
    segments = _segments(waypoints, zero, limits)
    if len(waypoints) < 3:
        return segments, 0
    v = zero
    for _ in range(3):
        durations = np.array([s.duration for s in segments])
        v = blend_velocities(waypoints, limits, durations)
        v[list(rest_at)] = 0.0
        segments = _segments(waypoints, v, limits)
    moving = np.any(v != 0.0, axis=1)
    checked = [False] * len(segments)
    while True:
        pending = [
            k for k in range(len(segments)) if not checked[k] and (moving[k] or moving[k + 1])
        ]
        bad = None
        for run in _runs(pending):
            bad = _first_bad(segments, run, limits, checker)
            for k in run if bad is None else run[: run.index(bad)]:
                checked[k] = True
            if bad is not None:
                break
        if bad is None:
            break
        for w in (bad, bad + 1):
            v[w] = 0.0
            moving[w] = False
        for k in range(max(bad - 1, 0), min(bad + 2, len(segments))):
            segments[k] = _ruckig_segment(limits, waypoints[k], v[k], waypoints[k + 1], v[k + 1])
            checked[k] = False
    stops = int(np.sum(~moving[1:-1]))
    return segments, stops


_CHAINS: OrderedDict[tuple[int, float], tuple[pin.Model, ChainArrays]] = OrderedDict()
_CHAINS_LOCK = threading.Lock()


def _chain(pm: PlanningModel, payload_kg: float) -> ChainArrays:
    """The RNEA arrays of ``pm``'s model with the payload: built once per model and payload
    (the last 16), not per plan (a model copy and a few hundred binding calls each)."""
    key = (id(pm.model), payload_kg)
    with _CHAINS_LOCK:  # planner threads share it
        kept = _CHAINS.get(key)
        if kept is None or kept[0] is not pm.model:  # an id reused by a newer model
            kept = _CHAINS[key] = (pm.model, chain_arrays(payload_model(pm, payload_kg)))
        _CHAINS.move_to_end(key)
        while len(_CHAINS) > 16:
            _CHAINS.popitem(last=False)
        return kept[1]


def payload_model(pm: PlanningModel, payload_kg: float) -> pin.Model:
    """A copy of the model with a point mass at the tool frame."""
    model = pin.Model(pm.model)
    if payload_kg > 0:
        frame = model.frames[pm.tool_frame_id]
        inertia = pin.Inertia(payload_kg, np.zeros(3), np.zeros((3, 3)))
        model.appendBodyToJoint(frame.parentJoint, inertia, frame.placement)
    return model


def _sample(
    segments: list[Trajectory], scale: float, dt_s: float
) -> tuple[_Array, _Array, _Array, _Array]:
    ends = np.cumsum([s.duration for s in segments])
    total = float(ends[-1]) * scale
    # a goal at the start is a path of length 0: one point at t = 0, then the end
    t_s = np.arange(0.0, total, dt_s) if total > 0.0 else np.zeros(1)
    t_s = np.append(t_s, max(total, dt_s)) if max(total, dt_s) - t_s[-1] > 1e-9 else t_s
    u = np.minimum(t_s / scale, float(ends[-1]))
    which = np.minimum(np.searchsorted(ends, u), len(segments) - 1)
    local = u - np.concatenate([[0.0], ends])[which]
    n = segments[0].degrees_of_freedom
    q, v, a = np.empty((t_s.size, n)), np.empty((t_s.size, n)), np.empty((t_s.size, n))
    for k in np.unique(which).tolist():
        rows = which == k
        q[rows], v[rows], a[rows] = _evaluate(segments[k], local[rows])
    v /= scale
    a /= scale**2
    # ruckig ends on the target up to rounding; a trajectory that ends at rest ends exactly.
    v[[0, -1]] = 0.0
    a[[0, -1]] = 0.0
    return t_s, q, v, a


def _torques(chain: ChainArrays, q: _Array, v: _Array, a: _Array) -> tuple[_Array, _Array]:
    """Torques and their gravity part at every sample (one compiled RNEA pass each)."""
    zero = np.zeros_like(v)
    return batch_rnea(chain, q, v, a), batch_rnea(chain, q, zero, zero)


def _torque_scale(
    tau: _Array, gravity: _Array, limit: _Array, names: tuple[str, ...], t_s: _Array
) -> float:
    """Smallest k >= 1 with |g + (tau - g)/k²| <= limit at every sample and joint."""
    over = np.abs(gravity) >= limit
    if np.any(over):
        i, j = np.argwhere(over)[0]
        raise PlanningError(
            "unreachable",
            f"holding the arm at t={t_s[i]:.2f} s needs {abs(gravity[i, j]):.2f} N·m at "
            f"{names[j]}, over its limit of {limit[j]:.2f} N·m (peak torque): no timing "
            "can fix that; lower the payload or choose another goal",
        )
    dynamic = tau - gravity
    room = np.where(dynamic > 0, limit - gravity, limit + gravity)  # > 0 here
    k2 = float(np.max(np.abs(dynamic) / room))
    return max(1.0, math.sqrt(k2) * (1.0 + 1e-6))


def time_path(
    pm: PlanningModel,
    waypoints: _Array,
    *,
    checker: CollisionChecker | None = None,
    payload_kg: float = 0.0,
    dt_s: float = 0.01,
    torque_limit_ratio: float = 1.0,
    rest_at: tuple[int, ...] = (),
) -> TimedTrajectory:
    """Time a collision-free polyline; see the module docstring for the method.

    The arm stops at the waypoints ``rest_at``, so that the segments on either side are the
    checked straight lines (the escape out of the padding is checked by other rules).
    """
    t0 = time.perf_counter()
    limits = pm.limits
    points = np.asarray(waypoints, dtype=float)
    segments, stops = _blend(points, limits, checker, rest_at)
    t_s, q, v, a = _sample(segments, 1.0, dt_s)
    q[0], q[-1] = points[0], points[-1]
    chain = _chain(pm, payload_kg)
    tau, gravity = _torques(chain, q, v, a)
    limit = limits.effort_nm * torque_limit_ratio
    scale = 1.0
    # Slowing down moves the samples along the path; re-check at the new ones (twice at most:
    # the torque varies smoothly, so the second correction is tiny).
    for _ in range(3):
        needed = _torque_scale(tau, gravity, limit, pm.joint_names, t_s)
        if needed <= 1.0:
            break
        scale *= needed
        t_s, q, v, a = _sample(segments, scale, dt_s)
        q[0], q[-1] = points[0], points[-1]
        tau, gravity = _torques(chain, q, v, a)
    ratio = float(np.max(np.abs(tau) / limits.effort_nm)) if len(tau) else 0.0
    return TimedTrajectory(
        t_s=t_s,
        q=q,
        v=v,
        a=a,
        tau_nm=tau,
        duration_s=float(t_s[-1]),
        time_scale=scale,
        max_torque_ratio=ratio,
        stops=stops,
        stats={"timing_time_s": time.perf_counter() - t0},
    )
