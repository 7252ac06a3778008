"""Issue 20's repros on the rig, as figures (run through ``bench/bench_bus_safety.py --issue20``).

1. the stop under a flood: while joint 1 moves, ``--floods`` times: 18 trajectories of
   about 15 MB each (a wrong model id, 50,000 points), a probe trajectory, then ``bus/stop``;
   the time from the stop's put to its status, to the first decelerating RPDO1 on the wire,
   the longest gap in the joint states, and whether the probe ever ran;
2. the ratchet: 69 back-to-back two-point trajectories, each starting 0.049 rad ahead of the
   measured position: the fastest measured velocity of joint 1 against its limit;
3. a trajectory put just before ``bus/stop``, 10 times: how often it started after the stop;
4. a model one module longer than the chain during a motion: how long joint 1 took from the
   fault to rest (the smooth stop takes about 0.4-0.6 s; the old clearing took 41 ms);
5. another master's RPDO1 + SYNC every 2 ms for 0.6 s: time to ``fault``, how far joint 1 went.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import can
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from common.canbus.objects import COB_RPDO1, COB_SYNC, POSITION_UNITS_PER_RAD  # noqa: E402
from common.fabric import keys  # noqa: E402
from common.fabric.messages import Sequence, Stop  # noqa: E402
from common.fabric.zenoh_conf import start_router  # noqa: E402
from common.model.sequence import model_id, parse_sequence  # noqa: E402
from services.actuator_bus.limits import bus_model  # noqa: E402
from tests.bus_offline import two_point  # noqa: E402
from tests.bus_rig import Rig, make_rig, ruckig_trajectory, wait_ready  # noqa: E402

SEQUENCE = "H1-L3(pivot=90)-L3"
NAMES = ("joint_1", "joint_2", "joint_3")
H = bus_model("x", SEQUENCE).hardware[0]

__all__ = ["run_issue20"]


def _q(rig: Rig) -> list[float]:
    return list(rig.joint_state()["position"])


def _moving(rig: Rig, dq: float) -> float:
    q0 = _q(rig)
    sign = -1.0 if q0[0] > 0 else 1.0
    traj, _ = ruckig_trajectory(
        rig.status().model_id, q0, [q0[0] + sign * dq, *q0[1:]], v_max=H.velocity_rad_s
    )
    t0 = rig.send(traj)
    rig.wait_status(lambda s: s.state == "executing", 10.0, t0)
    return t0


def _wall(rig: Rig, t_mono: float) -> float:
    return time.time() - (time.monotonic() - t_mono)


def _flood(rig: Rig, floods: int) -> None:
    point = {"q": [0.1234567890123456] * 3, "v": [0.0] * 3, "a": [0.0] * 3}
    big = json.dumps(
        {"model_id": "mod3-000000000000", "joint_names": list(NAMES),
         "points": [{"t": i * 0.01, **point} for i in range(50_000)]}
    ).encode()  # fmt: skip
    status_ms, decel_ms, gaps_ms, probes = [], [], [], 0
    for _ in range(floods):
        wait_ready(rig, 30.0, 0.0) if rig.status().state == "fault" else None
        t_move = _moving(rig, 0.8)
        time.sleep(0.25)
        q0 = _q(rig)
        probe, _ = ruckig_trajectory(rig.status().model_id, q0, [q0[0], q0[1] + 0.2, q0[2]])
        for _ in range(18):
            rig.client.put(keys.bus_trajectory(rig.robot), big)
        rig.send(probe)
        t_stop = rig.put(keys.bus_stop(rig.robot), Stop("flood"))
        t_answer, _ = rig.wait_status(lambda s: "flood" in s.reason, 10.0, t_stop)
        status_ms.append((t_answer - t_stop) * 1e3)
        rig.wait_status(lambda s: s.state == "idle", 10.0, t_stop)
        time.sleep(4.0)  # the flood's decoding and refusals
        wall_stop = _wall(rig, t_stop)
        rpdo = [(t, x) for t, n, x in list(rig.rpdo) if n == 1 and t > _wall(rig, t_move)]
        t = np.array([r[0] for r in rpdo])
        v = np.diff([r[1] for r in rpdo]) / np.diff(t).clip(1e-4)
        after = np.flatnonzero(t[1:] > wall_stop)
        # the first step after the stop that is slower than the one before it
        slower = [i for i in after if abs(v[i]) < abs(v[i - 1]) - 1e-3]
        decel_ms.append((t[1:][slower[0]] - wall_stop) * 1e3 if slower else float("nan"))
        with rig.lock:
            stamps = [tt for tt, _ in rig.states if tt > t_stop - 0.5]
            probes += any(
                s.state == "executing" and s.reason.startswith("trajectory of")
                for tt, s in rig.statuses
                if tt > t_stop
            )
        gaps_ms.append(float(np.diff(stamps).max()) * 1e3)
    print(
        f"stop under a flood of 18 x {len(big) / 1e6:.1f} MB, {floods} times: status after "
        f"{np.median(status_ms):.1f} ms median, {max(status_ms):.1f} ms worst; first "
        f"decelerating RPDO1 after {np.nanmedian(decel_ms):.1f} ms median, "
        f"{np.nanmax(decel_ms):.1f} worst; joint-state gap {max(gaps_ms):.0f} ms worst; "
        f"probe queued before the stop ran {probes} times"
    )


def _ratchet(rig: Rig) -> None:
    t0 = time.monotonic()
    sign = -1.0 if _q(rig)[0] > 0 else 1.0  # towards the far end: the room to ratchet
    for _ in range(69):
        q = np.array(_q(rig))
        start = q + np.array([0.049 * sign, 0, 0])
        t_sent = rig.send(two_point(rig.status().model_id, NAMES, start, start, 0.05))
        rig.wait_status(lambda s: s.state == "idle" or "refused" in s.reason, 10.0, t_sent)
        rig.wait_status(lambda s: s.state == "idle", 10.0, t_sent)
    # the streamed setpoints themselves (RPDO1 of node 1, one per cycle): their steps
    wall0 = _wall(rig, t0)
    x = np.array([x for t, n, x in list(rig.rpdo) if n == 1 and t > wall0])
    v = np.diff(x) * 100.0  # 100 Hz
    moved = x[-1] - x[0]
    print(
        f"ratchet, 69 trajectories 0.049 rad ahead: the setpoint of joint 1 moved {moved:.3f} "
        f"rad, its fastest step {np.abs(v).max():.4f} rad/s (limit {H.velocity_rad_s:.4f}); "
        f"was 1.235 rad at 3.45 rad/s measured"
    )


def _before_stop(rig: Rig) -> None:
    after = 0
    for _ in range(10):
        q0 = _q(rig)
        traj, _ = ruckig_trajectory(rig.status().model_id, q0, [q0[0] + 0.2, *q0[1:]])
        rig.send(traj)
        t_stop = rig.put(keys.bus_stop(rig.robot), Stop("right after"))
        t_s, _ = rig.wait_status(lambda s: "right after" in s.reason, 10.0, t_stop)
        time.sleep(0.6)
        with rig.lock:
            after += any(s.state == "executing" for t, s in rig.statuses if t > t_s)
    print(f"a trajectory put just before bus/stop, 10 times: started after the stop {after}")


def _longer_model(rig: Rig) -> None:
    q0 = _q(rig)
    sign = -1.0 if q0[0] > 0 else 1.0
    traj, _ = ruckig_trajectory(rig.status().model_id, q0, [q0[0] + sign * 2.0, *q0[1:]], v_max=0.8)
    t0 = rig.send(traj)  # 2.5 s at 0.8 rad/s: still moving when the bring-up fails
    rig.wait_status(lambda s: s.state == "executing", 10.0, t0)
    time.sleep(0.4)
    longer = SEQUENCE + "-L1"
    rig.put(
        keys.discovery_sequence(rig.robot), Sequence(longer, model_id(parse_sequence(longer)), ())
    )
    t_fault, _ = rig.wait_status(lambda s: s.state == "fault", 10.0, t0)
    time.sleep(1.5)
    with rig.lock:
        states = [(t, s["velocity"][0]) for t, s in rig.states if t > t_fault - 0.2]
    rest = [t for t, v in states if t > t_fault and abs(v) < 0.01]
    v_fault = max(abs(v) for t, v in states if t <= t_fault + 0.02)
    print(
        f"a longer model mid-motion: fault at {v_fault:.2f} rad/s, joint 1 at rest "
        f"{(rest[0] - t_fault) * 1e3:.0f} ms later (was 41 ms, cleared)"
    )
    wait_ready(rig, 30.0, rig.put(keys.bus_stop(rig.robot), Stop("clear")))


def _intruder(rig: Rig) -> None:
    q0 = _q(rig)
    bus = can.Bus(interface="virtual", channel=rig.channel)
    t0 = time.monotonic()
    target = round((q0[0] + 0.6) * POSITION_UNITS_PER_RAD).to_bytes(4, "little", signed=True)
    try:
        while time.monotonic() - t0 < 0.6:
            bus.send(can.Message(arbitration_id=COB_RPDO1 + 1, data=target, is_extended_id=False))
            bus.send(can.Message(arbitration_id=COB_SYNC, data=b"", is_extended_id=False))
            time.sleep(0.002)
    finally:
        bus.shutdown()
    t_fault, fault = rig.wait_status(lambda s: "another master" in s.reason, 5.0, t0)
    t_quick, _ = rig.wait_status(lambda s: "kept sending" in s.reason, 5.0, t0)
    time.sleep(1.0)
    moved = np.abs(rig.positions_since(t0)[:, 0] - q0[0]).max()
    print(
        f"another master, RPDO1 + SYNC every 2 ms for 0.6 s: fault after "
        f"{(t_fault - t0) * 1e3:.0f} ms ({fault.reason[:80]}...), quick stop after "
        f"{(t_quick - t0) * 1e3:.0f} ms; joint 1 went {moved:.3f} rad (was 0.44-0.51 rad)"
    )
    wait_ready(rig, 30.0, rig.put(keys.bus_stop(rig.robot), Stop("clear")))


def run_issue20(floods: int) -> None:
    with start_router() as router, make_rig(router, "benchissue20", SEQUENCE) as rig:
        wait_ready(rig, 30.0)
        for name, fn in (
            ("flood", lambda: _flood(rig, floods)),
            ("ratchet", lambda: _ratchet(rig)),
            ("before stop", lambda: _before_stop(rig)),
            ("longer model", lambda: _longer_model(rig)),
            ("intruder", lambda: _intruder(rig)),
        ):
            try:
                fn()
            except AssertionError as exc:  # a figure that could not be taken is said
                print(f"{name}: not measured: {str(exc)[:200]}")
            stats = rig.service.bus.loop.stats
            print(f"   (timing loop so far: {stats.missed} of {stats.cycles} cycles missed)")
