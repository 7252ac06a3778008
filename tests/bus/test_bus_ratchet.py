"""Issue 20 items 3 and 7: no ratchet past the limits, whatever a client sends in sequence.

The real executor (tests/bus_offline.py: its cycle driven by hand, as fast as the CPU goes):

- a seeded adversary sends 1,000 sequences of short trajectories, each valid alone (it passes
  the check when its own first point is the held setpoint), each starting up to 0.049 rad
  ahead of the measured position in the same direction, back to back; the stream of
  setpoints the drives would get never exceeds any limit (step, velocity, acceleration,
  jerk);
- the next level: commands interleaved at random (trajectory, stop, model/info with any
  limits, a plug and an unplug), the same invariant, and no trajectory starts while a model
  change is pending.
"""

from __future__ import annotations

import math

import numpy as np

from common.fabric.messages import ModelInfo
from services.actuator_bus.check import TrajectoryRefused, check_trajectory
from services.actuator_bus.limits import BusModel, LimitsRefused, bus_model
from tests.bus_offline import PERIOD_S, OfflineBus, stream_excess, two_point

SEQUENCE = "H1-L3(pivot=90)-L3"
NAMES = ("joint_1", "joint_2", "joint_3")
START_OFFSET_RAD = 0.049  # inside the bus's start tolerance of 0.05 rad


def _valid_alone(model: BusModel, rng: np.random.Generator, measured: np.ndarray, direction: float):  # type: ignore[no-untyped-def]
    """A two-point trajectory that the check accepts when its first point is the held one."""
    start = measured + direction * START_OFFSET_RAD * rng.uniform(0.5, 1.0, len(measured))
    step = direction * rng.uniform(0.0, 0.05, len(measured))
    lim = model.limits
    # a quintic rest to rest: peak v 1.875 d/T, a 5.774 d/T², jerk 60 d/T³
    d = np.abs(step).max() + 1e-6
    v = min(x.velocity_rad_s for x in lim)
    a = min(x.acceleration_rad_s2 for x in lim)
    j = min(x.jerk_rad_s3 for x in lim)
    duration = 1.1 * max(1.875 * d / v, math.sqrt(5.774 * d / a), (60 * d / j) ** (1 / 3), 0.02)
    duration = max(duration, rng.uniform(0.02, 0.2))
    trajectory = two_point(model.model_id, NAMES, start, start + step, duration)
    check_trajectory(model, trajectory, start, PERIOD_S)  # valid alone, or this raises
    return trajectory


def test_a_thousand_sequences_of_short_trajectories_never_ratchet_past_the_limits() -> None:
    rng = np.random.default_rng(20)
    off = OfflineBus.make(sag_rad=0.02)
    accepted = refused = 0
    try:
        model = off.bus.model
        for _ in range(1000):
            # ratchet one way for a sequence, towards the middle (so as to stay in range)
            direction = 1.0 if off.measured().mean() < 0 else -1.0
            for _ in range(int(rng.integers(2, 6))):
                trajectory = _valid_alone(model, rng, off.measured(), direction)
                if off.send(trajectory):
                    accepted += 1
                else:
                    refused += 1  # busy: it came while the last one ran
                off.cycle(int(rng.integers(1, 25)))  # next one before or after the end
            off.run_until_idle()
        excess = stream_excess(off.targets, model.limits)
    finally:
        off.close()
    assert accepted > 1000, (accepted, refused)  # the adversary did get through, a lot
    assert max(excess.values()) <= 1.0, excess
    q = np.array(off.targets)
    assert np.abs(q).max() < 2.9  # and never near a hard stop either


def _random_info(rng: np.random.Generator, model: BusModel) -> ModelInfo:
    """model/info of the current model with limits from anywhere: sane, tiny, zero, NaN,
    negative, wide."""
    choices = (0.0, 1e-9, math.nan, -1.0, 1e6)
    limits = []
    for hw in model.hardware:
        entry: dict[str, float] = {}
        for key, value in (
            ("velocity", hw.velocity_rad_s),
            ("acceleration", hw.acceleration_rad_s2),
            ("jerk", hw.jerk_rad_s3),
        ):
            if rng.random() < 0.5:
                entry[key] = value * rng.uniform(0.02, 1.0)  # a narrowing within the floor
            elif rng.random() < 0.3:
                entry[key] = float(rng.choice(choices))
        limits.append(entry)
    return ModelInfo(
        model_id=model.model_id, sequence=SEQUENCE, dof=3, joint_names=NAMES, limits=tuple(limits)
    )


def test_commands_interleaved_at_random_keep_the_stream_within_the_hardware() -> None:
    rng = np.random.default_rng(21)
    off = OfflineBus.make(sag_rad=0.02)
    counts = dict.fromkeys(("trajectory", "stop", "info", "plug", "unplug", "refused_info"), 0)
    try:
        bus = off.bus
        hardware = bus.model.hardware
        current_id = bus.model.model_id
        plugged = bus_model("mod4-plugged", SEQUENCE + "-L1")
        for _ in range(3000):
            command = rng.choice(["trajectory"] * 5 + ["stop", "info", "plug", "unplug"])
            counts[command] += 1
            if command == "trajectory":
                direction = 1.0 if off.measured().mean() < rng.uniform(-1, 1) else -1.0
                try:
                    trajectory = _valid_alone(bus.model, rng, off.measured(), direction)
                except TrajectoryRefused:
                    continue  # not valid alone under the narrowed limits: not sent
                pending = bus.model_change_pending
                started = off.send(trajectory)
                assert not (pending and started), "a trajectory started during a model change"
            elif command == "stop":
                assert bus.stop("fuzz") >= 0.0
            elif command == "info":
                try:
                    claim = bus_model(current_id, SEQUENCE, _random_info(rng, bus.model))
                except LimitsRefused:
                    counts["refused_info"] += 1  # the service says so and passes nothing on
                    continue
                bus.on_model(claim)
            elif command == "plug":
                bus.on_model(plugged)  # pending: the worker is not running here
            else:
                bus.on_model(bus_model(current_id, SEQUENCE))  # the chain as it was: cancels
            off.cycle(int(rng.integers(1, 40)))
        off.run_until_idle()
        excess = stream_excess(off.targets, hardware)
    finally:
        off.close()
    assert counts["refused_info"] > 50 and counts["stop"] > 100, counts
    assert max(excess.values()) <= 1.0, excess
