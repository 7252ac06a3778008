"""The actuator bus's bring-up worker: verify each new model against the chain, then enable.

For each new model (after the settle time, only the newest): read the chain over SDO and
verify the model against it (:func:`~.limits.verified_model`: a model that is not the chain
is refused, the current one kept), stop a running trajectory, attach the drives, configure
and enable them over SDO, wait for fresh feedback, then hold there (``idle``, ``ready``).
A newer model cancels the bring-up at its next step; a bring-up that fails for any other
reason stops a running motion smoothly (``fault``) and is tried again :data:`RETRIES` times.
Functions of an :class:`~.executor.ActuatorBus`, run on its ``bus-bringup`` thread.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from typing import TYPE_CHECKING

import numpy as np

from common.fabric.exceptions import MoirsError
from common.fabric.messages import JointState
from services.actuator_bus.limits import BusModel, ChainMismatch, DetectedDrive, verified_model
from services.actuator_bus.motion import Hold

if TYPE_CHECKING:
    from services.actuator_bus.executor import ActuatorBus

__all__ = ["RETRIES", "bring_up_worker", "on_model", "refresh_if_current", "take_deferred"]

log = logging.getLogger("moirs.actuator_bus")


#: a bring-up that failed (no SDO answer, ...) is tried this many more times, 0.3 s apart, if no
#: newer model came: after a burst of plugs and unplugs the last chain comes up by itself
RETRIES = 2
_RETRY_S = 0.3


class _Superseded(Exception):
    """A newer model arrived during a bring-up: drop this one, bring up that one."""


def on_model(bus: ActuatorBus, model: BusModel) -> None:
    """A model arrived. The one rule of what it does to a motion:

    - the current model (same id), up and not in fault: only its limits are taken (they may
      narrow the hardware's, never widen them), between motions; the motion goes on, and a
      bring-up of any other model still pending is cancelled;
    - any other: it is pending (no trajectory starts meanwhile) and the worker takes the
      newest after the settle time; a newer one cancels the bring-up of an older one. If it
      is the chain, a running motion is stopped smoothly, then the drives come up; if it is
      not, it is refused and the current model and motion go on; if the bring-up fails in
      another way, a running motion is stopped smoothly and the bus is in ``fault``.
    """
    with bus._lock:
        bus._model_gen += 1
        if refresh_if_current(bus, model):
            bus._wanted = None
            return
        bus._wanted = model
    bus._models.put(model)


def refresh_if_current(bus: ActuatorBus, model: BusModel) -> bool:
    """With the lock held: if ``model`` is the one already up, take only its claimed
    limits, at once when no motion runs, else once it ended. Discovery's sequence and
    modelgen's info name the same model one after the other; the second must not bring the
    drives up again, nor stop a trajectory on them."""
    current = bus.model
    if current is None or not bus._ready or bus.state == "fault":
        return False
    if model.model_id != current.model_id:
        return False
    try:
        refreshed = verified_model(model, bus._detected, None)
    except ChainMismatch as exc:
        log.warning("ignored model %s: %s", model.model_id, exc)
        return True
    if refreshed.limits != current.limits:
        bus._deferred = refreshed
        take_deferred(bus)
    return True


def take_deferred(bus: ActuatorBus) -> None:
    """With the lock held: new limits of the current model take effect between motions."""
    deferred = bus._deferred
    if deferred is None or not bus._motion_at_rest() or bus.state != "idle":
        return
    bus._deferred = None
    if bus.model is not None and deferred.model_id == bus.model.model_id:
        bus.model = deferred
        log.info("limits of %s narrowed by model/info", deferred.model_id)


def _check_current(bus: ActuatorBus, gen: int) -> None:
    if bus._model_gen != gen:
        raise _Superseded


def bring_up_worker(bus: ActuatorBus) -> None:
    """The worker thread's loop: bring up the newest wanted model (``bus._wanted``; a None on
    ``bus._models`` ends it). Only the newest counts: a newer model cancels the bring-up of an
    older one at its next step."""
    tries = 0
    while True:
        if bus._models.get() is None:
            return
        # While discovery enumerates, the chain grows module by module: wait until it has
        # settled (this also keeps our SDO traffic off the channels discovery is still reading).
        while True:
            try:
                if bus._models.get(timeout=bus.options.settle_s) is None:
                    return
            except queue.Empty:
                break
        with bus._lock:
            model, gen = bus._wanted, bus._model_gen
            if model is None or refresh_if_current(bus, model):
                bus._wanted = None  # it came up while this one waited
                continue
        try:
            _bring_up(bus, model, gen)
            tries = 0
        except _Superseded:
            log.info("bring-up of %s cancelled: a newer model came", model.model_id)
            tries = 0
            continue
        except Exception as exc:
            if not isinstance(exc, MoirsError):
                log.exception("bring-up of %s failed", model.model_id)
            _failed(bus, model, str(exc) if isinstance(exc, MoirsError) else repr(exc))
            with bus._lock:
                if bus._model_gen == gen and tries < RETRIES:
                    tries += 1
                    threading.Timer(_RETRY_S, bus._models.put, (model,)).start()
                    continue
            tries = 0
        with bus._lock:
            if bus._model_gen == gen:
                bus._wanted = None


def _failed(bus: ActuatorBus, model: BusModel, why: str) -> None:
    """A bring-up failed: a running motion ends with the smooth stop, never by clearing it."""
    with bus._lock:
        reason = f"bringing up model {model.model_id} failed: {why}"
        if bus.model is not None and not bus._motion_at_rest():
            bus._stop_motion("fault", f"{reason}; stopping")
        else:
            bus._set("fault", reason)
        bus._force = True
    bus._publish()


def _verify(bus: ActuatorBus, model: BusModel) -> tuple[BusModel, list[DetectedDrive]]:
    """``model`` with its hardware limits, after reading the chain on our bus."""
    drives, extra = bus.drives.read_chain(model)
    return verified_model(model, drives, extra), drives


def _bring_up(bus: ActuatorBus, model: BusModel, gen: int) -> None:
    try:
        model, detected = _verify(bus, model)
        _check_current(bus, gen)
    except ChainMismatch as exc:
        with bus._lock:
            kept = bus._ready and bus.model is not None
            state = bus.state if kept else "fault"
            then = f"; still driving {bus.model.model_id}" if kept and bus.model else ""
            bus._set(state, f"refused model {model.model_id}: {exc}{then}")
            bus._force = True
        bus._publish()
        return
    with bus._lock:
        if bus.state == "executing":
            bus._stop_motion("stopping", f"new model {model.model_id} ({model.sequence})")
    bus._publish()
    deadline = time.monotonic() + 10.0
    while time.monotonic() < deadline:  # let the stop finish on the old drives
        with bus._lock:
            if bus.state != "stopping" and (bus.state != "fault" or bus._motion_at_rest()):
                break
        time.sleep(bus.options.period_s)
    with bus._lock:
        _check_current(bus, gen)
        if not bus._motion_at_rest():
            raise MoirsError("the arm did not come to rest within 10 s")
        bus._ready = False
        bus._motion = bus._pending = None  # no RPDOs while the drives come up
        bus.model = model
        bus._names = model.joint_names
        bus._enabled = np.ones(model.dof, dtype=bool)
        bus._lost_joints, bus._fault_reasons = set(), []
        bus._foreign_at_alarm = None
        bus._detected = detected
        bus.drives.attach(model)
        bus._set(bus.state, f"bringing up the drives of {model.sequence}")
    bus._publish()
    o = bus.options
    bus.drives.bring_up(o.period_s, o.following_error_rad, o.following_error_timeout_ms)
    _check_current(bus, gen)
    cycles = bus.drives.feedback.cycles
    wait_until = time.monotonic() + 1.0
    while bus.drives.feedback.cycles <= cycles + 1:  # a fresh measured position
        if time.monotonic() > wait_until:
            raise MoirsError(f"no TPDO feedback from the drives of {model.model_id}")
        time.sleep(o.period_s / 2)
    fb = bus.drives.feedback
    JointState(
        fb.stamp_ns,
        model.joint_names,
        tuple(fb.position.tolist()),
        tuple(fb.velocity.tolist()),
        tuple(fb.effort.tolist()),
    ).to_json()  # the shape check the hot path skips
    with bus._lock:
        _check_current(bus, gen)
        bus.drives.take_faults()  # what happened before Operation enabled is history
        bus.drives.rearm()
        bus._start(Hold(fb.position.copy()))
        bus._setpoint = None
        bus._ready = True
        bus._wanted = None  # what was wanted is up (a newer one raised above)
        bus._set(
            "idle", f"ready: {model.dof} drives of {model.sequence} in CSP at {o.cycle_hz:g} Hz"
        )
    bus._publish()
