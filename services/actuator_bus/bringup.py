"""The actuator bus's bring-up worker: verify each new model against the chain, then enable.

For each new model (after the settle time, only the newest): read the chain over SDO and
verify the model against it (:func:`~.limits.verified_model`: a model that is not the chain
is refused, the current one kept), stop a running trajectory, attach the drives, configure
and enable them over SDO, wait for fresh feedback, then hold there (``idle``, ``ready``).
Functions of an :class:`~.executor.ActuatorBus`, run on its ``bus-bringup`` thread.
"""

from __future__ import annotations

import logging
import queue
import time
from typing import TYPE_CHECKING

import numpy as np

from common.fabric.exceptions import MoirsError
from common.fabric.messages import JointState
from services.actuator_bus.limits import BusModel, ChainMismatch, DetectedDrive, verified_model
from services.actuator_bus.motion import Hold

if TYPE_CHECKING:
    from services.actuator_bus.executor import ActuatorBus

__all__ = ["bring_up_worker"]

log = logging.getLogger("moirs.actuator_bus")


def bring_up_worker(bus: ActuatorBus) -> None:
    """The worker thread's loop: bring up each new model (``bus._models``; None ends it)."""
    while True:
        model = bus._models.get()
        # While discovery enumerates, the chain grows module by module: wait until it has
        # settled, and bring up only the newest model (this also keeps our SDO traffic
        # off the channels discovery is still reading).
        while model is not None:
            try:
                newer = bus._models.get(timeout=bus.options.settle_s)
            except queue.Empty:
                break
            model = newer if newer is not None else None
        if model is None:
            return
        with bus._lock:
            if bus._refresh_if_current(model):  # it came up while this one waited
                continue
        try:
            _bring_up(bus, model)
        except MoirsError as exc:
            with bus._lock:
                bus._ready = False
                bus._motion = bus._pending = None
                bus._set("fault", f"bringing up model {model.model_id} failed: {exc}")
            bus._publish()
        except Exception as exc:
            log.exception("bring-up of %s failed", model.model_id)
            with bus._lock:
                bus._set("fault", f"bringing up model {model.model_id} failed: {exc!r}")
            bus._publish()


def _verify(bus: ActuatorBus, model: BusModel) -> tuple[BusModel, list[DetectedDrive]]:
    """``model`` with its hardware limits, after reading the chain on our bus."""
    drives, extra = bus.drives.read_chain(model)
    return verified_model(model, drives, extra), drives


def _bring_up(bus: ActuatorBus, model: BusModel) -> None:
    try:
        model, detected = _verify(bus, model)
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
        bus._ready = False
        bus._motion = bus._pending = None  # no RPDOs while the drives come up
        bus.model = model
        bus._names = model.joint_names
        bus._enabled = np.ones(model.dof, dtype=bool)
        bus._lost_joints, bus._fault_reasons = set(), []
        bus._detected = detected
        bus.drives.attach(model)
        bus._set(bus.state, f"bringing up the drives of {model.sequence}")
    bus._publish()
    o = bus.options
    bus.drives.bring_up(o.period_s, o.following_error_rad, o.following_error_timeout_ms)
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
        bus.drives.take_faults()  # what happened before Operation enabled is history
        bus.drives.rearm()
        bus._start(Hold(fb.position.copy()))
        bus._setpoint = None
        bus._ready = True
        bus._set(
            "idle", f"ready: {model.dof} drives of {model.sequence} in CSP at {o.cycle_hz:g} Hz"
        )
    bus._publish()
