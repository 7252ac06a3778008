"""The real :class:`ActuatorBus` with its cycle driven by hand, as fast as the CPU goes.

No timing thread, no drives: a python-can ``virtual`` bus that nobody listens to, the model
put in place as a bring-up would, and :meth:`OfflineBus.cycle` calling the executor's own
cycle. What the executor would send as RPDO1 targets is recorded, so that a test can check
the stream of setpoints the drives would get (tests/bus/test_bus_ratchet.py). The measured
position follows the setpoint two cycles late with a static sag, like the simulated servo.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import can
import numpy as np

from common.canbus.objects import (
    PRODUCT_CODES,
    REVISION_NUMBER,
    VENDOR_ID,
    ModuleDescriptor,
    ModuleIdentity,
)
from common.fabric.messages import Status, Trajectory, TrajectoryPoint
from common.model.sequence import parse_sequence
from services.actuator_bus.check import SLACK, TrajectoryRefused
from services.actuator_bus.executor import ActuatorBus, BusOptions
from services.actuator_bus.limits import (
    BusModel,
    DetectedDrive,
    JointLimits,
    bus_model,
    verified_model,
)
from services.actuator_bus.motion import Hold

PERIOD_S = 0.01
#: one RPDO1 unit (µrad) of rounding in a target, as a velocity / acceleration / jerk
_QUANTUM_RAD = 1e-6


@dataclass
class OfflineBus:
    bus: ActuatorBus
    sag_rad: np.ndarray
    targets: list[np.ndarray] = field(default_factory=list)
    statuses: list[Status] = field(default_factory=list)

    @classmethod
    def make(cls, sequence: str = "H1-L3(pivot=90)-L3", sag_rad: float = 0.02) -> OfflineBus:
        statuses: list[Status] = []
        can_bus = can.Bus(interface="virtual", channel=f"offline-{time.monotonic_ns()}")
        bus = ActuatorBus(can_bus, statuses.append, lambda _: None, BusOptions())
        model = bus_model("mod-offline", sequence)
        offline = cls(bus, np.full(model.dof, sag_rad), statuses=statuses)
        bus.drives.send_sync = lambda: None  # type: ignore[method-assign]
        bus.drives.check_watchdogs = lambda *a: None  # type: ignore[method-assign]
        bus.drives.send_targets = offline._record  # type: ignore[method-assign]
        offline.install(model, np.zeros(model.dof))
        return offline

    def install(self, model: BusModel, q: np.ndarray) -> None:
        """``model`` up and holding ``q``, as the bring-up leaves it."""
        bus = self.bus
        detected = drives_of(model.sequence)
        verified = verified_model(model, detected, None)
        with bus._lock:
            bus._detected = detected
            bus.model = verified
            bus._names = model.joint_names
            bus._enabled = np.ones(model.dof, dtype=bool)
            bus.drives.attach(verified)
            bus._start(Hold(q.copy()))
            bus._setpoint = None
            bus._ready = True
            bus._set("idle", "ready: offline")
        self.cycle()

    def _record(self, targets: np.ndarray, enabled: np.ndarray | None = None) -> None:
        self.targets.append(np.array(targets, dtype=float))

    def cycle(self, n: int = 1) -> None:
        for _ in range(n):
            self.bus._cycle()
            if len(self.targets) >= 3:  # the servo: two cycles behind, sagging
                self.bus.drives.feedback.position[:] = self.targets[-3] - self.sag_rad

    def run_until_idle(self, max_s: float = 30.0) -> None:
        for _ in range(round(max_s / PERIOD_S)):
            if self.bus.state != "executing" and self.bus.state != "stopping":
                break
            self.cycle()
        self.cycle(3)

    def measured(self) -> np.ndarray:
        return self.bus.drives.feedback.position.copy()

    def send(self, trajectory: Trajectory) -> bool:
        return self.send_seq(trajectory, None)

    def send_seq(self, trajectory: Trajectory, seq: int | None) -> bool:
        """Execute ``trajectory`` numbered ``seq`` (None: now); False if refused."""
        try:
            self.bus.execute(trajectory, seq)
        except TrajectoryRefused:
            return False
        return True

    def close(self) -> None:
        self.bus.close()


def drives_of(sequence: str) -> list[DetectedDrive]:
    """What the drives of ``sequence`` would answer to the bus's reads at bring-up."""
    out = []
    for i, unit in enumerate(parse_sequence(sequence).units):
        identity = ModuleIdentity(VENDOR_ID, PRODUCT_CODES[unit.kind], REVISION_NUMBER, i)
        descriptor = ModuleDescriptor.from_unit(unit.kind, unit.k, unit.pivot_deg, unit.port_deg)
        out.append(DetectedDrive(i + 1, identity, descriptor))
    return out


def two_point(model_id: str, names: tuple[str, ...], q0, q1, duration_s: float) -> Trajectory:
    """Rest to rest from ``q0`` to ``q1`` in ``duration_s``: the quintic the bus interpolates."""
    z = tuple(0.0 for _ in q0)
    return Trajectory(
        model_id,
        names,
        (
            TrajectoryPoint(0.0, tuple(map(float, q0)), z, z),
            TrajectoryPoint(duration_s, tuple(map(float, q1)), z, z),
        ),
    )


def stream_excess(targets: list[np.ndarray], limits: tuple[JointLimits, ...]) -> dict[str, float]:
    """The worst ratio of the stream's velocity, acceleration and jerk (differences of
    consecutive targets over the period) to each joint's limit, beyond the check's slack and
    one µrad of rounding; <= 1 means within."""
    q = np.array(targets)
    out = {}
    for order, (what, field_name) in enumerate(
        (
            ("velocity", "velocity_rad_s"),
            ("acceleration", "acceleration_rad_s2"),
            ("jerk", "jerk_rad_s3"),
        ),
        start=1,
    ):
        diff = np.diff(q, n=order, axis=0) / PERIOD_S**order
        limit = np.array([getattr(lim, field_name) for lim in limits])
        allowed = limit * (1 + SLACK[what]) + 2**order * _QUANTUM_RAD / PERIOD_S**order
        out[what] = float((np.abs(diff) / allowed).max(initial=0.0))
    return out


__all__ = ["PERIOD_S", "OfflineBus", "drives_of", "stream_excess", "two_point"]
