"""The actuator bus's brain: models, trajectories, stops and faults, on top of the timing loop.

States (``bus/status``): ``idle`` (drives enabled, holding), ``executing`` (streaming a
trajectory), ``stopping`` (a ruckig stop after ``bus/stop`` or a new model), ``fault`` (a
module failed: the others are stopped with ruckig and held; a new model clears it).

Threads: the timing loop (:class:`CycleLoop`) samples the current motion, streams RPDOs and the
SYNC, and applies the faults the watchdogs queued; a worker brings the drives of each new model
up over SDO; Zenoh callbacks only check and hand over. One lock guards the shared state.
"""

from __future__ import annotations

import json
import logging
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can
import numpy as np

from common.fabric.messages import Status, Trajectory
from services.actuator_bus.bringup import bring_up_worker
from services.actuator_bus.check import (
    DEFAULT_START_TOLERANCE_RAD,
    TrajectoryRefused,
    check_trajectory,
)
from services.actuator_bus.drives import DriveBus, DriveFault, Feedback
from services.actuator_bus.limits import BusModel, ChainMismatch, DetectedDrive, verified_model
from services.actuator_bus.motion import Hold, Motion, PathMotion, StopMotion
from services.actuator_bus.restart import RestartMarker
from services.actuator_bus.streamer import CycleLoop

__all__ = ["ActuatorBus", "BusOptions"]

log = logging.getLogger("moirs.actuator_bus")


@dataclass(frozen=True, slots=True)
class BusOptions:
    cycle_hz: float = 100.0
    start_tolerance_rad: float = DEFAULT_START_TOLERANCE_RAD
    following_error_rad: float = 0.1
    following_error_timeout_ms: int = 50
    #: a new model is brought up once no newer one came for this long (s)
    settle_s: float = 0.3
    #: where the bus notes that it is executing, so that a restarted bus can say it aborted
    state_file: Path | None = None
    #: this many failed cycles, without as many good ones in a row between: the bus cannot
    #: recover and asks to exit
    fatal_cycles: int = 50

    @property
    def period_s(self) -> float:
        return 1.0 / self.cycle_hz


class ActuatorBus:
    """Executes trajectories on ``bus``; ``publish(message)`` sends a Status, ``publish_raw``
    the joint-state JSON bytes (the hot path, see :meth:`_on_feedback`)."""

    def __init__(
        self,
        bus: can.BusABC,
        publish_status: Callable[[Status], None],
        publish_joint_state: Callable[[bytes], None],
        options: BusOptions | None = None,
        on_fatal: Callable[[str], None] | None = None,
    ) -> None:
        self.options = options or BusOptions()
        self._on_fatal = on_fatal
        self._publish_status = publish_status
        self._publish_joint_state = publish_joint_state
        self._lock = threading.RLock()
        self.drives = DriveBus(bus, on_feedback=self._on_feedback)
        self.model: BusModel | None = None
        self.state, self.reason = "idle", "no model yet"
        self._published: Status | None = None
        self._ready = False  # drives of self.model enabled and holding
        self._motion: Motion | None = None
        self._motion_k0 = 0
        self._k = 0
        self._setpoint: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        #: targets for the next SYNC, and which joints get them
        self._pending: tuple[np.ndarray, np.ndarray] | None = None
        self._enabled = np.zeros(0, dtype=bool)
        self._names: tuple[str, ...] = ()
        self._lost_joints: set[int] = set()
        self._fault_reasons: list[str] = []
        self._detected: list[DetectedDrive] = []  # what the current model's nodes said
        self._failed_cycles = self._good_cycles = 0
        self._refusal: dict[str, Any] | None = None  # put once with the next status
        self._force = False  # publish the next status even if it repeats the last one
        self._marker = RestartMarker(self.options.state_file)
        self._models: queue.Queue[BusModel | None] = queue.Queue()
        self._worker = threading.Thread(
            target=bring_up_worker, args=(self,), daemon=True, name="bus-bringup"
        )
        self.loop = CycleLoop(self.options.period_s, self._on_cycle)
        # TPDOs silent for 10 cycles, and at least 150 ms (a loaded simulator stalls ~0.1 s): gone
        self._tpdo_timeout_ns = round(max(10 * self.options.period_s, 0.15) * 1e9)
        aborted = self._marker.take()
        if aborted:  # the first word of a bus that was restarted while it executed
            self._set(
                "fault",
                f"aborted: restarted during a trajectory ({aborted}); the drives "
                "held where they were; waiting for the model",
            )
        self._publish()

    def start(self) -> ActuatorBus:
        self._worker.start()
        self.loop.start()
        return self

    def close(self) -> None:
        self._models.put(None)
        self.loop.stop()
        if self._worker.is_alive():
            self._worker.join(timeout=5.0)
        self.drives.close()

    # -- status -------------------------------------------------------------------------------
    def _set(self, state: str, reason: str) -> None:
        self.state, self.reason = state, reason

    def _publish(self) -> None:
        with self._lock:
            extra = {"refusal": self._refusal} if self._refusal is not None else {}
            model_id = self.model.model_id if self.model else ""
            status = Status(self.state, self.reason, model_id, extra=extra)
            if status == self._published and not self._force:
                return
            self._published, self._refusal, self._force = status, None, False
            if self.state != "executing":
                self._marker.clear()
        log.info("status %s: %s", status.state, status.reason)
        self._publish_status(status)

    # -- inputs (Zenoh callbacks) -------------------------------------------------------------
    def on_model(self, model: BusModel) -> None:
        """A model arrived: bring its drives up (after stopping), unless it is the current one;
        then only its claimed limits may narrow the hardware's."""
        with self._lock:
            if self._refresh_if_current(model):
                return
        self._models.put(model)

    def _refresh_if_current(self, model: BusModel) -> bool:
        """With the lock held: if ``model`` is the one already up, take only its claimed
        limits (they may narrow the hardware's, never widen them) and say so. Discovery's
        sequence and modelgen's info name the same model one after the other; the second
        must not bring the drives up again, nor stop a trajectory on them."""
        current = self.model
        if current is None or not self._ready or self.state == "fault":
            return False
        if model.model_id != current.model_id:
            return False
        try:
            self.model = verified_model(model, self._detected, None)
        except ChainMismatch as exc:
            log.warning("ignored model %s: %s", model.model_id, exc)
        return True

    def execute(self, trajectory: Trajectory) -> None:
        """Check ``trajectory`` and start it, or raise TrajectoryRefused (also put on
        ``bus/status``). The check runs in the caller's thread without the lock, so that the
        timing loop never waits for it."""
        try:
            with self._lock:
                model = self.model
                if model is None or not self._ready:
                    raise TrajectoryRefused("refused: no model is ready on the bus yet")
                if self.state == "fault":
                    raise TrajectoryRefused(f"refused: in fault ({self.reason})")
                if self.state != "idle":
                    raise TrajectoryRefused(f"refused: busy ({self.state}); stop first")
                measured = self.drives.feedback.position.copy()
            path = check_trajectory(
                model,
                trajectory,
                measured,
                self.options.period_s,
                self.options.start_tolerance_rad,
            )
            with self._lock:
                if self.model is not model or not self._ready or self.state != "idle":
                    raise TrajectoryRefused(
                        f"refused: the bus changed while the trajectory was checked "
                        f"({self.state}: {self.reason})"
                    )
                motion = PathMotion(path)
                what = f"trajectory of {len(trajectory.points)} points, {motion.duration_s:.2f} s"
                self._marker.mark(f"{what}, model {model.model_id}")
                self._start(motion)
                self._set("executing", what)
                self._force = True
        except TrajectoryRefused as exc:
            with self._lock:
                reason = str(exc) if str(exc).startswith("refused") else f"refused: {exc}"
                self.reason = reason
                self._refusal = exc.detail or None
                self._force = True  # every refusal is an answer, even one like the last
            self._publish()
            raise
        self._publish()

    def stop(self, reason: str = "") -> None:
        """Bring the arm to rest; in fault, also bring the drives up again: a fault that no
        longer holds clears (a lost module that is really gone fails that, and says so)."""
        with self._lock:
            why = f"stop requested{': ' + reason if reason else ''}"
            if self.state == "executing":
                self._stop_motion("stopping", why)
            elif self.state == "fault" and self.model is not None:
                if not self._motion_at_rest():
                    # a fault's stop is under way: the bring-up below waits for it
                    self._set("fault", f"{self.reason}; {why}: clearing once at rest")
                self._models.put(self.model)
            self._force = True
        self._publish()

    # -- motions ------------------------------------------------------------------------------
    def _start(self, motion: Motion) -> None:
        # t = 0 of the motion is the setpoint of the cycle that last ran (a stop starts from
        # it); the next cycle sends the motion at t = one period, so the targets are continuous.
        self._motion = motion
        self._motion_k0 = self._k

    def _motion_at_rest(self) -> bool:
        return (
            self._motion is None
            or isinstance(self._motion, Hold)
            or self._motion.done((self._k - self._motion_k0) * self.options.period_s)
        )

    def _stop_motion(self, state: str, reason: str) -> None:
        assert self.model is not None
        if self._setpoint is not None:
            q, v, a = self._setpoint
            self._start(StopMotion(q, v, a, self.model.limits))
        self._set(state, reason)

    # -- the cycle (timing thread) ------------------------------------------------------------
    def _on_cycle(self, deadline_k: int) -> None:
        try:
            self._cycle()
            # Failures count until as many good cycles in a row: a cycle that fails every
            # other time (the hold's targets) is still failing.
            self._good_cycles += 1
            if self._good_cycles >= self.options.fatal_cycles:
                self._failed_cycles = 0
        except Exception as exc:  # the bus must never wedge: fault, hold, say so
            self._good_cycles = 0
            self._cycle_failed(exc)

    def _cycle_failed(self, exc: Exception) -> None:
        self._failed_cycles += 1
        if self._failed_cycles == 1:
            log.exception("the cycle failed; holding")
        fatal = self._failed_cycles >= self.options.fatal_cycles
        with self._lock:
            self._pending = None  # no targets: a CSP drive holds its last one
            self._recover_motion()
            if self.state != "fault" or fatal:
                what = "cannot recover, exiting" if fatal else "holding"
                self._set("fault", f"internal error in the cycle: {exc!r}; {what}")
                self._force = True
        try:
            self._publish()
        except Exception:
            log.exception("cannot publish the status")
        if fatal and self._on_fatal is not None:
            self._on_fatal(self.reason)

    def _recover_motion(self) -> None:
        """After a failed cycle: a ruckig stop from the last good setpoint the first time (a
        smooth stop), else hold it (or the measured position, if the setpoint is not finite).
        """
        sp = self._setpoint
        moving = sp is not None and not isinstance(self._motion, Hold)
        if self._failed_cycles == 1 and moving and sp is not None and self.model is not None:
            try:
                if not all(np.isfinite(x).all() for x in sp):
                    raise ValueError(f"the last setpoint is not finite: {sp}")
                self._start(StopMotion(*sp, self.model.limits))
                return
            except Exception:
                log.exception("no stop from the last setpoint; holding")
        q = None if sp is None else sp[0]
        if q is None or not np.isfinite(q).all():
            q = self.drives.feedback.position.copy()
        if np.isfinite(q).all():
            self._start(Hold(q))
            self._setpoint = (q, np.zeros_like(q), np.zeros_like(q))

    def _cycle(self) -> None:
        # At the deadline, before anything else: the targets computed last cycle, then the
        # SYNC at which the drives latch them (CiA 402 CSP). Both go out before the burst of
        # TPDOs that the SYNC triggers competes for the GIL, so the SYNC's jitter is the loop's.
        pending = self._pending
        if self.model is not None:  # no SYNC before there are drives to serve
            if pending is not None:
                self.drives.send_targets(*pending)
            self.drives.send_sync()
        targets = None
        with self._lock:
            # Motion time counts the cycles that ran, not the deadlines: after a missed cycle the
            # motion is one period late rather than one period jumped (the drives interpolate
            # over one period, so a jump would be a velocity spike).
            self._k += 1
            k = self._k
            if self._ready:
                self.drives.check_watchdogs(
                    time.monotonic_ns(), self._tpdo_timeout_ns, self.loop.period_ns
                )
                faults = self.drives.take_faults()
                if faults:
                    self._on_faults(faults)
            motion = self._motion
            if motion is not None:
                # Sent at the next deadline, latched at that SYNC, reached linearly one period
                # later: the arm follows the setpoints two periods late (docs §Streaming).
                t_s = (k - self._motion_k0) * self.options.period_s
                self._setpoint = motion.sample(t_s)
                targets = self._setpoint[0]
                if not isinstance(motion, Hold) and motion.done(t_s):
                    self._finish(motion)
            enabled = self._enabled
        self._pending = None if targets is None else (targets, enabled)
        if (
            self._force
            or self._published is None
            or (self.state, self.reason) != (self._published.state, self._published.reason)
        ):
            self._publish()

    def _finish(self, motion: Motion) -> None:
        assert self._setpoint is not None
        self._start(Hold(self._setpoint[0]))
        if self.state == "executing":
            self._set("idle", "trajectory done")
        elif self.state == "stopping":
            self._set("idle", f"stopped ({self.reason})")
        elif self.state == "fault":
            self._set("fault", f"{'; '.join(self._fault_reasons)}; the other joints are at rest")

    def _on_faults(self, faults: list[DriveFault]) -> None:
        for fault in sorted(faults, key=lambda f: f.joint):
            self._enabled[fault.joint] = False
            if fault.lost:
                self._lost_joints.add(fault.joint)
                self.drives.drop(fault.joint)
            self._fault_reasons.append(fault.reason)
            log.error("fault: %s", fault.reason)
        remaining = [self._names[j] for j in np.flatnonzero(self._enabled)]
        action = f"stopping {', '.join(remaining)}" if remaining else "no joint left to stop"
        self._stop_motion("fault", f"{'; '.join(self._fault_reasons)}; {action}")

    # -- joint states (CAN receive thread) ----------------------------------------------------
    def _on_feedback(self, fb: Feedback) -> None:
        # The hot path: JSON by hand, not Message.to_json (its JSON-Schema check costs ~0.6 ms,
        # more than a 500 Hz cycle allows). The shape was validated once in _bring_up.
        live = self.drives.expected
        sel: slice | np.ndarray = slice(None)
        names = self._names
        if not live.all():
            names, sel = tuple(n for n, e in zip(self._names, live, strict=True) if e), live
        self._publish_joint_state(
            json.dumps(
                {
                    "stamp_ns": fb.stamp_ns,
                    "name": names,
                    "position": fb.position[sel].tolist(),
                    "velocity": fb.velocity[sel].tolist(),
                    "effort": fb.effort[sel].tolist(),
                },
                separators=(",", ":"),
            ).encode()
        )
