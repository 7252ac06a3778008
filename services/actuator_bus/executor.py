"""The actuator bus's brain: models, trajectories, stops and faults, on top of the timing loop.

States (``bus/status``): ``idle`` (drives enabled, holding), ``executing`` (streaming a
trajectory), ``stopping`` (a ruckig stop after ``bus/stop`` or a new model), ``fault`` (a
module failed: the others are stopped with ruckig and held; a new model clears it).

Every command gets an order number on arrival, before any decoding: the router's timestamp
of the sample (:func:`~common.fabric.ordering.order_of`) or :meth:`ActuatorBus.next_seq`,
NTP64 times both. ``bus/stop`` is latched: it cancels the running motion and every trajectory
whose number is lower (sent before it, still being decoded or checked); only a trajectory with
a higher number starts again. What a new model does to a
motion is decided in :meth:`ActuatorBus.on_model` and the bring-up worker (:mod:`.bringup`).

Threads: the timing loop (:class:`CycleLoop`) samples the current motion, streams RPDOs and the
SYNC, and applies the faults the watchdogs queued; a worker brings the drives of each new model
up over SDO; Zenoh callbacks only check and hand over. One lock guards the shared state.
"""

from __future__ import annotations

import json
import logging
import queue
import struct
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can
import numpy as np

from common.canbus.cia402 import Controlword
from common.canbus.objects import COB_RPDO2
from common.fabric.messages import Status, Trajectory
from common.fabric.ordering import ntp64_now
from services.actuator_bus import bringup
from services.actuator_bus.bringup import bring_up_worker
from services.actuator_bus.check import (
    DEFAULT_START_TOLERANCE_RAD,
    TrajectoryArrays,
    TrajectoryRefused,
    check_trajectory,
    points_of,
)
from services.actuator_bus.drives import DriveBus, DriveFault, Feedback
from services.actuator_bus.limits import BusModel, DetectedDrive
from services.actuator_bus.motion import Hold, Motion, PathMotion, safe_stop
from services.actuator_bus.restart import RestartMarker
from services.actuator_bus.streamer import CycleLoop

__all__ = ["ActuatorBus", "BusOptions"]

log = logging.getLogger("moirs.actuator_bus")

#: another master's frames after the alarm's cycle that are still the tail of its burst (an
#: RPDO1 and its SYNC); more, and it is still sending: quick stop
_BURST_TAIL_FRAMES = 2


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
        # reentrant: stop() and refuse() hold it across their change and its publish
        self._publish_lock = threading.RLock()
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
        #: wakes the bring-up worker; what it brings up is ``_wanted`` (None: nothing)
        self._models: queue.Queue[BusModel | None] = queue.Queue()
        self._wanted: BusModel | None = None
        self._model_gen = 0  # +1 for every model message: a newer one cancels a bring-up
        #: the current model again, with narrower limits, taken once no motion runs
        self._deferred: BusModel | None = None
        self._seq_lock = threading.Lock()
        self._last_seq = 0
        self._stop_seq = 0  # the latch: trajectories numbered below it are cancelled
        self._alarms: list[str] = []  # from other threads (another master): fault at the cycle
        #: another master's frames seen so far (:meth:`foreign_frame`), and their count at the
        #: cycle that took the first alarm (None: no alarm since the last bring-up, or the
        #: drives are in quick stop already)
        self._foreign = 0
        self._foreign_at_alarm: int | None = None
        self._alarm_k = 0  # the cycle that took the first alarm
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
        # Never called with the state lock held. The publish lock keeps the statuses on the
        # wire in the order of the states: a status built by one thread is put before another
        # thread builds the next (else a stop's "stopping" could overtake "executing").
        with self._publish_lock:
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
    def next_seq(self) -> int:
        """The number of a command that arrives now: the clock as NTP64, the scale of Zenoh's
        timestamps (:mod:`common.fabric.ordering`), and above every number given or seen so far."""
        with self._seq_lock:
            self._last_seq = max(self._last_seq + 1, ntp64_now())
            return self._last_seq

    def observe_seq(self, seq: int) -> int:
        """``seq``, a router's timestamp of a command: every later :meth:`next_seq` is above it
        (a router whose clock runs ahead must not make a later query look older)."""
        with self._seq_lock:
            self._last_seq = max(self._last_seq, seq)
        return seq

    @property
    def stop_seq(self) -> int:
        """The latch: the number of the last ``bus/stop``; trajectories below it are cancelled."""
        return self._stop_seq

    @property
    def model_change_pending(self) -> bool:
        return self._wanted is not None

    def on_model(self, model: BusModel) -> None:
        """A model arrived: what it does to a motion is decided in one place,
        :func:`~.bringup.on_model` (docs/actuator-bus.md §Bring-up)."""
        bringup.on_model(self, model)

    def _refresh_if_current(self, model: BusModel) -> bool:
        return bringup.refresh_if_current(self, model)

    def _take_deferred(self) -> None:
        bringup.take_deferred(self)

    def refuse(self, exc: TrajectoryRefused) -> None:
        """Answer a trajectory with a refusal on ``bus/status`` (the state is unchanged)."""
        with self._publish_lock:
            with self._lock:
                self.reason = str(exc) if str(exc).startswith("refused") else f"refused: {exc}"
                self._refusal = exc.detail or None
                self._force = True  # every refusal is an answer, even one like the last
            self._publish()

    def note(self, reason: str) -> None:
        """Say ``reason`` on ``bus/status`` (state unchanged): e.g. a refused model/info."""
        with self._publish_lock:
            with self._lock:
                self.reason = reason
                self._force = True
            self._publish()

    def alarm(self, reason: str) -> None:
        """From any thread: a fault of the whole bus (another master), applied at the next
        cycle: a smooth stop, then ``fault`` until ``bus/stop``. If the other master goes on
        sending (:meth:`foreign_frame`) after that cycle, the drives get CiA 402 quick stop."""
        with self._lock:
            self._alarms.append(reason)

    def foreign_frame(self) -> None:
        """From any thread: one more frame of another master (RPDO, SYNC, NMT, SDO download).

        A CSP drive obeys the latest RPDO1 from anyone, so a smooth stop streamed against a
        master that keeps sending loses: the arm went 0.5 rad at the other master's pace.
        Quick stop makes the drives stop on their own and ignore every target until they are
        enabled again (the bring-up after ``bus/stop``)."""
        self._foreign += 1  # one int, from one thread at a time (the CAN receive thread)

    def _admissible(self, seq: int) -> None:
        """With the lock held: refuse unless a trajectory numbered ``seq`` may start now."""
        if seq < self._stop_seq:
            raise TrajectoryRefused(
                "refused: cancelled by a bus/stop that came after it; send it again"
            )
        if self.model is None or not self._ready:
            raise TrajectoryRefused("refused: no model is ready on the bus yet")
        if self.state == "fault":
            raise TrajectoryRefused(f"refused: in fault ({self.reason})")
        if self._wanted is not None:
            raise TrajectoryRefused(
                f"refused: model {self._wanted.model_id} ({self._wanted.sequence}) is coming "
                f"up; re-plan once it is ready"
            )
        if self.state != "idle" or not isinstance(self._motion, Hold):
            raise TrajectoryRefused(f"refused: busy ({self.state}); stop first")

    def execute(self, trajectory: Trajectory | TrajectoryArrays, seq: int | None = None) -> float:
        """Check ``trajectory`` and start it, or raise TrajectoryRefused (also put on
        ``bus/status``); returns the duration of the motion (s). ``seq``: its number on arrival
        (None: it arrives now). The check runs in the caller's thread without the lock, so that
        the timing loop never waits for it. The path starts from the bus's own held setpoint."""
        seq = self.next_seq() if seq is None else seq
        try:
            with self._lock:
                self._admissible(seq)
                self._take_deferred()
                model, hold = self.model, self._motion
                assert model is not None and isinstance(hold, Hold)
                measured = self.drives.feedback.position.copy()
            path = check_trajectory(
                model,
                trajectory,
                measured,
                self.options.period_s,
                self.options.start_tolerance_rad,
                q_held=hold.q,
            )
            with self._lock:
                self._admissible(seq)
                if self.model is not model or self._motion is not hold:
                    raise TrajectoryRefused(
                        f"refused: the bus changed while the trajectory was checked "
                        f"({self.state}: {self.reason})"
                    )
                motion = PathMotion(path)
                what = f"trajectory of {points_of(trajectory)} points, {motion.duration_s:.2f} s"
                self._marker.mark(f"{what}, model {model.model_id}")
                self._start(motion)
                self._set("executing", what)
                self._force = True
        except TrajectoryRefused as exc:
            self.refuse(exc)
            raise
        self._publish()
        return motion.duration_s

    def stop(self, reason: str = "", seq: int | None = None) -> float:
        """Bring the arm to rest and latch (see the module docstring); in fault, also bring the
        drives up again: a fault that no longer holds clears (a lost module that is really gone
        fails that, and says so). Returns the time until the setpoints are at rest (s)."""
        seq = self.next_seq() if seq is None else seq
        # The publish lock across the change and its publish: no other status (a refusal of a
        # trajectory this stop cancelled) is built in between and put in place of the stop's
        with self._publish_lock:
            rest_s = self._stop_latched(reason, seq)
            self._publish()
        return rest_s

    def _stop_latched(self, reason: str, seq: int) -> float:
        with self._lock:
            self._stop_seq = max(self._stop_seq, seq)
            why = f"stop requested{': ' + reason if reason else ''}"
            if self.state == "executing":
                self._stop_motion("stopping", why)
            elif self.state in ("idle", "stopping") and self._ready:
                # at rest or on its way: said, and latched (see the module docstring)
                self.reason = f"{why}; latched" if self.state == "idle" else self.reason
            elif self.state == "fault" and self.model is not None:
                if not self._motion_at_rest():
                    # a fault's stop is under way: the bring-up below waits for it
                    self._set("fault", f"{self.reason}; {why}: clearing once at rest")
                # the operator's word: bring up what the bus drives (discovery names a newer
                # chain again when it changes), not a pending model that failed
                self._wanted = self.model
                self._model_gen += 1
                self._models.put(self.model)
            self._force = True
            return self.time_to_rest_s()

    def time_to_rest_s(self) -> float:
        """Until the current motion's setpoints are at rest (0 when holding), plus the two
        periods the drives follow behind the setpoints."""
        with self._lock:
            motion = self._motion
            if motion is None or isinstance(motion, Hold):
                return 0.0
            elapsed = (self._k - self._motion_k0) * self.options.period_s
            return max(0.0, motion.duration_s - elapsed) + 2 * self.options.period_s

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
        """With the lock held: a stop from the current setpoint, under the hardware's limits
        (:func:`~.motion.safe_stop`); when no stop can be planned, CiA 402 quick stop."""
        assert self.model is not None
        if self._setpoint is not None:  # from a hold too: it ends at once, "at rest"
            stop = safe_stop(*self._setpoint, self.model.hardware or self.model.limits)
            if stop is None:
                self._quick_stop()
                state, reason = "fault", f"{reason}; no stop could be planned: quick stop"
            else:
                self._start(stop)
        self._set(state, reason)

    def _quick_stop(self) -> None:
        """With the lock held: controlword Quick stop (RPDO2) to every enabled drive, and no
        more targets: each drive brings itself to rest and holds (CiA 402 state 11)."""
        assert self.model is not None
        word = struct.pack("<H", int(Controlword.QUICK_STOP))
        for j, node_id in enumerate(self.model.node_ids):
            if j < len(self._enabled) and self._enabled[j]:
                self.drives.network.send_message(COB_RPDO2 + node_id, word)
        self._motion = self._pending = None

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
            if all(np.isfinite(x).all() for x in sp):
                stop = safe_stop(*sp, self.model.hardware or self.model.limits)
                if stop is not None:
                    self._start(stop)
                    return
            log.error("no stop from the last setpoint %s; holding", sp)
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
            # Faults first: a stop they start begins at the setpoint last sent, and its first
            # sample goes out in this cycle (after the count, it would repeat that setpoint).
            if self._ready:
                self.drives.check_watchdogs(
                    time.monotonic_ns(), self._tpdo_timeout_ns, self.loop.period_ns
                )
                faults = self.drives.take_faults()
                if faults:
                    self._on_faults(faults)
            if self._alarms:
                self._on_alarms()
            if (
                self._foreign_at_alarm is not None
                and self._k > self._alarm_k
                and self._foreign > self._foreign_at_alarm + _BURST_TAIL_FRAMES
            ):
                self._on_persistent_master()
            self._k += 1
            k = self._k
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
        self._take_deferred()

    def _on_alarms(self) -> None:
        """With the lock held: faults of the whole bus (another master): stop, say why."""
        alarms, self._alarms = self._alarms, []
        new = [r for r in dict.fromkeys(alarms) if r not in self._fault_reasons]
        if not new:
            return
        self._fault_reasons.extend(new)
        for reason in new:
            log.error("fault: %s", reason)
        if self._foreign_at_alarm is None:
            self._foreign_at_alarm, self._alarm_k = self._foreign, self._k
        if self.model is None:
            self._set("fault", "; ".join(self._fault_reasons))
            return
        self._stop_motion("fault", f"{'; '.join(self._fault_reasons)}; stopping")

    def _on_persistent_master(self) -> None:
        """With the lock held: another master sent on after the alarm's stop began."""
        self._foreign_at_alarm = None  # the drives hold until the next bring-up
        reason = (
            "another master kept sending after the stop began: quick stop (the drives stop "
            "on their own and ignore every target until bus/stop brings them up again)"
        )
        if self.model is None or reason in self._fault_reasons:
            return
        self._quick_stop()
        self._fault_reasons.append(reason)
        log.error("fault: %s", reason)
        self._set("fault", "; ".join(self._fault_reasons))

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
