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

import can
import numpy as np

from common.fabric.exceptions import MoirsError
from common.fabric.messages import JointState, Status, Trajectory
from services.actuator_bus.drives import DriveBus, DriveFault, Feedback
from services.actuator_bus.motion import (
    DEFAULT_START_TOLERANCE_RAD,
    BusModel,
    Hold,
    Motion,
    StopMotion,
    TrajectoryMotion,
    TrajectoryRefused,
    check_trajectory,
)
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
    ) -> None:
        self.options = options or BusOptions()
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
        self._models: queue.Queue[BusModel | None] = queue.Queue()
        self._worker = threading.Thread(target=self._work, daemon=True, name="bus-bringup")
        self.loop = CycleLoop(self.options.period_s, self._on_cycle)
        # TPDOs silent for 10 cycles, and at least 150 ms (a loaded simulator stalls ~0.1 s): gone
        self._tpdo_timeout_ns = round(max(10 * self.options.period_s, 0.15) * 1e9)
        self._publish()

    def start(self) -> ActuatorBus:
        self._worker.start()
        self.loop.start()
        return self

    def close(self) -> None:
        self._models.put(None)
        self.loop.stop()
        self._worker.join(timeout=5.0)
        self.drives.close()

    # -- status -------------------------------------------------------------------------------
    def _set(self, state: str, reason: str) -> None:
        self.state, self.reason = state, reason

    def _publish(self) -> None:
        with self._lock:
            status = Status(self.state, self.reason, self.model.model_id if self.model else "")
            if status == self._published:
                return
            self._published = status
        log.info("status %s: %s", status.state, status.reason)
        self._publish_status(status)

    # -- inputs (Zenoh callbacks) -------------------------------------------------------------
    def on_model(self, model: BusModel) -> None:
        """A model arrived: bring its drives up (after stopping), unless it is the current one."""
        with self._lock:
            same = self.model is not None and model.model_id == self.model.model_id
            if same and self._ready and self.state != "fault":
                self.model = model  # e.g. model/info after discovery/sequence: newer limits
                return
        self._models.put(model)

    def execute(self, trajectory: Trajectory) -> None:
        """Start ``trajectory``, or raise TrajectoryRefused (also put on ``bus/status``)."""
        try:
            with self._lock:
                if self.model is None or not self._ready:
                    raise TrajectoryRefused("refused: no model is ready on the bus yet")
                if self.state == "fault":
                    raise TrajectoryRefused(f"refused: in fault ({self.reason})")
                if self.state != "idle":
                    raise TrajectoryRefused(f"refused: busy ({self.state}); stop first")
                check_trajectory(
                    self.model,
                    trajectory,
                    self.drives.feedback.position,
                    self.options.start_tolerance_rad,
                )
                motion = TrajectoryMotion(trajectory)
                self._start(motion)
                self._set(
                    "executing",
                    f"trajectory of {len(trajectory.points)} points, {motion.duration_s:.2f} s",
                )
        except TrajectoryRefused as exc:
            with self._lock:
                reason = str(exc) if str(exc).startswith("refused") else f"refused: {exc}"
                self.reason = reason
            self._publish()
            raise
        self._publish()

    def stop(self, reason: str = "") -> None:
        """A smooth stop; in fault with every module still there, it also re-enables them."""
        with self._lock:
            why = f"stop requested{': ' + reason if reason else ''}"
            if self.state == "executing":
                self._stop_motion("stopping", why)
            elif self.state == "fault" and self.model is not None and self._motion_at_rest():
                if self._lost_joints:
                    self.reason = (
                        f"{self.reason}; a stop cannot clear it: "
                        f"{self.model.module_label(min(self._lost_joints))} is gone, "
                        f"waiting for a new model"
                    )
                else:
                    self._models.put(self.model)  # acknowledge: fault reset, enable again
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
        if self._published is None or (self.state, self.reason) != (
            self._published.state,
            self._published.reason,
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

    # -- bring-up (worker thread) -------------------------------------------------------------
    def _work(self) -> None:
        while True:
            model = self._models.get()
            # While discovery enumerates, the chain grows module by module: wait until it has
            # settled, and bring up only the newest model (this also keeps our SDO traffic
            # off the channels discovery is still reading).
            while model is not None:
                try:
                    newer = self._models.get(timeout=self.options.settle_s)
                except queue.Empty:
                    break
                model = newer if newer is not None else None
            if model is None:
                return
            try:
                self._bring_up(model)
            except MoirsError as exc:
                with self._lock:
                    self._ready = False
                    self._motion = self._pending = None
                    self._set("fault", f"bringing up model {model.model_id} failed: {exc}")
                self._publish()
            except Exception as exc:
                log.exception("bring-up of %s failed", model.model_id)
                with self._lock:
                    self._set("fault", f"bringing up model {model.model_id} failed: {exc!r}")
                self._publish()

    def _bring_up(self, model: BusModel) -> None:
        with self._lock:
            if self.state == "executing":
                self._stop_motion("stopping", f"new model {model.model_id} ({model.sequence})")
        self._publish()
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline:  # let the stop finish on the old drives
            with self._lock:
                if self.state != "stopping" and (self.state != "fault" or self._motion_at_rest()):
                    break
            time.sleep(self.options.period_s)
        with self._lock:
            self._ready = False
            self._motion = self._pending = None  # no RPDOs while the drives come up
            self.model = model
            self._names = model.joint_names
            self._enabled = np.ones(model.dof, dtype=bool)
            self._lost_joints, self._fault_reasons = set(), []
            self.drives.attach(model)
            self._set(self.state, f"bringing up the drives of {model.sequence}")
        self._publish()
        o = self.options
        self.drives.bring_up(o.period_s, o.following_error_rad, o.following_error_timeout_ms)
        cycles = self.drives.feedback.cycles
        wait_until = time.monotonic() + 1.0
        while self.drives.feedback.cycles <= cycles + 1:  # a fresh measured position
            if time.monotonic() > wait_until:
                raise MoirsError(f"no TPDO feedback from the drives of {model.model_id}")
            time.sleep(o.period_s / 2)
        fb = self.drives.feedback
        JointState(
            fb.stamp_ns, model.joint_names, tuple(fb.position), tuple(fb.velocity), tuple(fb.effort)
        ).to_json()  # the shape check the hot path skips
        with self._lock:
            self.drives.take_faults()  # what happened before Operation enabled is history
            self.drives.rearm()
            self._start(Hold(fb.position.copy()))
            self._setpoint = None
            self._ready = True
            self._set(
                "idle", f"ready: {model.dof} drives of {model.sequence} in CSP at {o.cycle_hz:g} Hz"
            )
        self._publish()
