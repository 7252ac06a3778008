"""Module loss under CPU starvation (issue 11, item 4): busy loops on both cores, no false loss.

Two processes spin at full speed (one per core of the CI box) for a bounded time while the arm
holds and moves at 100 Hz, and a 45,000-point trajectory is checked. Neither the bus nor
discovery may declare a module lost: the bus measures silence between receive timestamps, and
discovery's heartbeat check does the same.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from collections.abc import Iterator

import numpy as np
import pytest

from common.fabric import keys
from common.fabric.messages import Stop
from tests.bus_rig import Rig, make_rig, ruckig_trajectory, wait_ready
from tests.conftest import wait_for

ROBOT = "abstarve"
SEQUENCE = "H1-L3(pivot=90)-L3"
BUSY_S = 12.0


@pytest.fixture
def busy() -> Iterator[list[subprocess.Popen[bytes]]]:
    """One spinning process per core, killed at the end (and by themselves after 120 s)."""
    code = "import time\nend = time.monotonic() + 120\nwhile time.monotonic() < end: pass"
    procs = [
        subprocess.Popen([sys.executable, "-c", code]) for _ in range(max(2, os.cpu_count() or 2))
    ]
    try:
        yield procs
    finally:
        for proc in procs:
            proc.kill()
            proc.wait()


@pytest.mark.slow
def test_no_false_module_loss_with_both_cores_busy(zenoh_router, busy) -> None:
    with make_rig(zenoh_router, ROBOT, SEQUENCE) as rig:
        ready = wait_ready(rig, 20.0)
        t0 = time.monotonic()
        _move_and_check(rig, ready.model_id, t0)
        with rig.lock:
            statuses = [s for t, s in rig.statuses if t > t0]
        faults = [s for s in statuses if s.state == "fault" or "lost" in s.reason]
        assert not faults, faults
        assert all(s.model_id == ready.model_id for s in statuses)  # discovery cut nothing
        assert all(p.poll() is None for p in busy)  # the load lasted the whole test


def _settled(rig: Rig, goal: list[float]) -> list[float]:
    """The measured position once the arm is at ``goal`` and still: "trajectory done" is
    the setpoints', and a starved simulator's arm follows them late, as a real one can."""
    wait_for(
        lambda: (
            np.abs(np.array(rig.joint_state()["position"]) - goal).max() < 0.01
            and np.abs(rig.joint_state()["velocity"]).max() < 0.01
        ),
        timeout_s=10.0,
        what=f"the arm to settle on {goal}",
    )
    return list(rig.joint_state()["position"])


def _move_and_check(rig: Rig, model_id: str, t0: float) -> None:
    sign = 1.0
    q0 = list(rig.joint_state()["position"])
    while time.monotonic() - t0 < BUSY_S - 4.0:
        goal = [q0[0] + 0.3 * sign, q0[1] - 0.2 * sign, q0[2] + 0.3 * sign]
        trajectory, path = ruckig_trajectory(model_id, q0, goal, v_max=0.8, dt=0.01)
        t_sent = rig.send(trajectory)
        rig.wait_status(lambda s: s.reason == "trajectory done", path.duration + 10.0, t_sent)
        q0 = _settled(rig, goal)
        sign = -sign
    # a 45,000-point trajectory while starving: checked, started, stopped, no loss
    long, _ = ruckig_trajectory(model_id, q0, [q0[0] + 0.05, *q0[1:]], v_max=1.1e-4, dt=0.01)
    t_sent = rig.send(long)
    rig.wait_status(lambda s: s.state == "executing", 30.0, t_sent)
    # a second of it by the bus's own stamps (a starved test thread sees them late)
    end_ns = rig.joint_state()["stamp_ns"] + 1_000_000_000
    wait_for(lambda: rig.joint_state()["stamp_ns"] > end_ns, 10.0, "a second of the motion")
    t_stop = rig.put(keys.bus_stop(rig.robot), Stop("test"))
    rig.wait_status(lambda s: s.state == "idle", 10.0, t_stop)
