"""What the bus streams: setpoints over time.

A *motion* gives the setpoint ``(q, v, a)`` of every joint at a time ``t_s`` since it began:

- :class:`Hold`: stand still at ``q``;
- :class:`PathMotion`: a checked trajectory, i.e. the :class:`~.check.StreamedPath` that
  :func:`~.check.check_trajectory` returned (a quintic Hermite between the points, sampled at
  every cycle): what was checked is exactly what is streamed;
- :class:`StopMotion`: from a setpoint to rest with ruckig (community edition, velocity
  interface with target velocity 0) under each joint's acceleration and jerk limits.

The model, its limits and the check live in :mod:`.limits` and :mod:`.check`; their names
are re-exported here.
"""

from __future__ import annotations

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
    "BusModel",
    "Hold",
    "JointLimits",
    "Motion",
    "PathMotion",
    "StopMotion",
    "TrajectoryRefused",
    "bus_model",
    "check_trajectory",
]

Array = NDArray[np.float64]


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

    def sample(self, t_s: float) -> tuple[Array, Array, Array]:
        i = min(max(round(t_s / self.path.period_s), 0), self._last)
        if i == self._last:
            return self.path.q[i], self._zero, self._zero
        return self.path.q[i], self.path.v[i], self.path.a[i]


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
