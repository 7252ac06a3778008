"""What the bus streams: setpoints over time.

A *motion* gives the setpoint ``(q, v, a)`` of every joint at a time ``t_s`` since it began:

- :class:`Hold`: stand still at ``q``;
- :class:`PathMotion`: a checked trajectory, i.e. the :class:`~.check.StreamedPath` that
  :func:`~.check.check_trajectory` returned (a quintic Hermite between the points, sampled at
  every cycle): what was checked is exactly what is streamed;
- :class:`StopMotion`: from a setpoint to rest with ruckig (community edition, velocity
  interface with target velocity 0) under each joint's acceleration and jerk limits;
- :class:`BrakeMotion`: from a setpoint to rest at the fixed
  :data:`FALLBACK_DECELERATION_RAD_S2`, when ruckig finds no stop.

:func:`safe_stop` is how the bus stops: ruckig under the hardware's limits (never numbers from
the wire), else the brake, else None: then the bus sends CiA 402 quick stop.

The model, its limits and the check live in :mod:`.limits` and :mod:`.check`; their names
are re-exported here.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence

import numpy as np
import ruckig
from numpy.typing import NDArray

from common.fabric.exceptions import MoirsError
from services.actuator_bus.check import (
    DEFAULT_START_TOLERANCE_RAD,
    StreamedPath,
    TrajectoryRefused,
    check_trajectory,
)
from services.actuator_bus.limits import BusModel, JointLimits, bus_model

__all__ = [
    "DEFAULT_START_TOLERANCE_RAD",
    "FALLBACK_DECELERATION_RAD_S2",
    "BrakeMotion",
    "BusModel",
    "Hold",
    "JointLimits",
    "Motion",
    "PathMotion",
    "StopMotion",
    "TrajectoryRefused",
    "bus_model",
    "check_trajectory",
    "safe_stop",
]

Array = NDArray[np.float64]

log = logging.getLogger("moirs.actuator_bus")

#: the brake's deceleration when ruckig finds no stop: below every actuator's hardware
#: acceleration in the catalogue (H 2.56, L 4.25 rad/s²), so that every module can follow it
FALLBACK_DECELERATION_RAD_S2 = 2.0


class Motion:
    """Setpoints over time; ``sample(t_s)`` returns ``(q, v, a)`` arrays, one value per joint."""

    duration_s: float = 0.0

    def sample(self, t_s: float) -> tuple[Array, Array, Array]:
        raise NotImplementedError

    def done(self, t_s: float) -> bool:
        return t_s >= self.duration_s


class Hold(Motion):
    def __init__(self, q: Sequence[float] | Array) -> None:
        self.q = np.array(q, dtype=float)
        self._zero = np.zeros_like(self.q)

    def sample(self, t_s: float) -> tuple[Array, Array, Array]:
        return self.q, self._zero, self._zero


class PathMotion(Motion):
    """Streams a checked path: cycle ``i`` after the start gets sample ``i``."""

    def __init__(self, path: StreamedPath) -> None:
        self.path = path
        self.duration_s = path.duration_s
        self._last = len(path.q) - 1
        self._zero = np.zeros(path.q.shape[1])
        # v and a of each sample by central differences (held before and after): a stop that
        # starts from them continues the stream of differences to second order, where the
        # backward ones lag half a period (v) and a period (a), a jerk spike at the junction
        h = path.period_s
        qp = np.concatenate([path.q[:1], path.q, path.q[-1:]])
        self._v = (qp[2:] - qp[:-2]) / (2 * h)
        self._a = (qp[2:] - 2 * qp[1:-1] + qp[:-2]) / (h * h)

    def sample(self, t_s: float) -> tuple[Array, Array, Array]:
        i = min(max(round(t_s / self.path.period_s), 0), self._last)
        if i == self._last:
            return self.path.q[i], self._zero, self._zero
        return self.path.q[i], self._v[i], self._a[i]


class StopMotion(Motion):
    """Rest from ``(q, v, a)`` under ``limits``: ruckig's time-optimal, time-synchronised stop."""

    def __init__(self, q: Array, v: Array, a: Array, limits: Sequence[JointLimits]) -> None:
        n = len(q)
        inp = ruckig.InputParameter(n)
        inp.control_interface = ruckig.ControlInterface.Velocity
        inp.current_position = [float(x) for x in q]
        inp.current_velocity = [float(x) for x in v]
        # Start inside the acceleration limits, or ruckig has no valid profile.
        inp.current_acceleration = [
            float(np.clip(x, -lim.acceleration_rad_s2, lim.acceleration_rad_s2))
            for x, lim in zip(a, limits, strict=True)
        ]
        inp.target_velocity = [0.0] * n
        inp.target_acceleration = [0.0] * n
        inp.max_velocity = [
            max(lim.velocity_rad_s, abs(float(x))) for lim, x in zip(limits, v, strict=True)
        ]
        inp.max_acceleration = [lim.acceleration_rad_s2 for lim in limits]
        inp.max_jerk = [lim.jerk_rad_s3 for lim in limits]
        self.trajectory = ruckig.Trajectory(n)
        result = ruckig.Ruckig(n).calculate(inp, self.trajectory)
        if result not in (ruckig.Result.Working, ruckig.Result.Finished):
            raise MoirsError(f"ruckig found no stop from v={list(v)}: {result}")
        self.duration_s = float(self.trajectory.duration)
        self.limits = tuple(limits)

    def sample(self, t_s: float) -> tuple[Array, Array, Array]:
        q, v, a = self.trajectory.at_time(min(max(t_s, 0.0), self.duration_s))
        return np.asarray(q), np.asarray(v), np.asarray(a)


class BrakeMotion(Motion):
    """Rest from ``(q, v)``: each joint decelerates at ``deceleration`` until it stands (the
    acceleration steps once, at the start: a fallback, not a profile)."""

    def __init__(
        self, q: Array, v: Array, deceleration_rad_s2: float = FALLBACK_DECELERATION_RAD_S2
    ) -> None:
        self.q0 = np.array(q, dtype=float)
        self.v0 = np.array(v, dtype=float)
        if not (np.isfinite(self.q0).all() and np.isfinite(self.v0).all()):
            raise MoirsError(f"no brake from a setpoint that is not finite: q={q}, v={v}")
        if not (math.isfinite(deceleration_rad_s2) and deceleration_rad_s2 > 0):
            raise MoirsError(f"brake deceleration {deceleration_rad_s2!r} must be > 0")
        self.d = np.where(self.v0 >= 0, -deceleration_rad_s2, deceleration_rad_s2)
        self.t_end = np.abs(self.v0) / deceleration_rad_s2
        self.duration_s = float(self.t_end.max(initial=0.0))

    def sample(self, t_s: float) -> tuple[Array, Array, Array]:
        t = np.minimum(max(t_s, 0.0), self.t_end)
        q = self.q0 + self.v0 * t + 0.5 * self.d * t * t
        moving = t_s < self.t_end
        return q, np.where(moving, self.v0 + self.d * t, 0.0), np.where(moving, self.d, 0.0)


def safe_stop(q: Array, v: Array, a: Array, hardware: Sequence[JointLimits]) -> Motion | None:
    """The stop from setpoint ``(q, v, a)``: ruckig under ``hardware`` (the limits the drives'
    identities give), else :class:`BrakeMotion`, else None (the caller quick-stops)."""
    if not all(np.isfinite(x).all() for x in (q, v, a)):
        log.error("no stop from a setpoint that is not finite (q=%s, v=%s): quick stop", q, v)
        return None
    try:
        stop = StopMotion(q, v, a, hardware)
        if math.isfinite(stop.duration_s) and stop.duration_s < 60.0:
            return stop
        log.error("ruckig planned a stop of %s s from v=%s; braking", stop.duration_s, list(v))
    except Exception as exc:  # ruckig raises or returns an error for what it cannot plan
        log.error("no ruckig stop from v=%s (%s); braking", list(v), exc)
    try:
        return BrakeMotion(q, v)
    except Exception as exc:
        log.error("no brake either (%s): quick stop", exc)
        return None
