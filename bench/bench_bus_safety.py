"""Actuator-bus safety benchmark (issue 11): the trajectory check, and module loss under load.

1. ``check_trajectory`` of a 1,000-point and a 45,000-point 6-joint trajectory (wall time,
   median and worst of repeated runs; the conversion of the points to arrays included);
2. the timing loop while a 45,000-point trajectory is checked (cycles missed, worst lateness);
3. planned motions (the planner's output, 10 ms points) streamed at 100-500 Hz: how far the
   streamed velocity, acceleration and jerk go over the limits (sets ``check.SLACK``);
4. false module losses: the in-process rig (simulated chain, discovery, bus at 100 Hz on one
   GIL: harsher than separate processes) moving back and forth for ``--minutes`` with a busy
   loop on every core; counts ``lost`` faults and chain cuts;
5. issue 20's repros on the rig (``--issue20``, :mod:`bench_bus_issue20`): the stop under a
   flood of maximum-size trajectories, the ratchet, a trajectory put just before a stop, a
   longer model mid-motion, another master's RPDO and SYNC.

Run: ``python bench/bench_bus_safety.py [--minutes 10] [--skip-load] [--issue20 [--only]]``.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import can
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from common.fabric.messages import Trajectory, TrajectoryPoint  # noqa: E402
from common.fabric.zenoh_conf import start_router  # noqa: E402
from services.actuator_bus.check import check_trajectory  # noqa: E402
from services.actuator_bus.executor import ActuatorBus, BusOptions  # noqa: E402
from services.actuator_bus.limits import bus_model  # noqa: E402
from tests.bus_rig import make_rig, ruckig_trajectory, wait_ready  # noqa: E402

SIX = "H1-H3(pivot=90)-H3-L3-L3-L1"


def _six_joint(points: int, model_id: str = "mod6-bench") -> Trajectory:
    """A 6-joint rest-to-rest jerk-limited motion: ``points`` points, 10 ms apart."""
    import ruckig

    inp = ruckig.InputParameter(6)
    inp.current_position, inp.target_position = [0.0] * 6, [0.5, -0.4, 0.6, -0.5, 0.4, -0.6]
    inp.max_velocity, inp.max_acceleration, inp.max_jerk = [1.0] * 6, [2.0] * 6, [40.0] * 6
    path = ruckig.Trajectory(6)
    ruckig.Ruckig(6).calculate(inp, path)
    scale = (points - 1) * 0.01 / path.duration  # stretched in time: slower, still smooth
    pts = []
    for k in range(points):
        q, v, a = path.at_time(min(k * 0.01 / scale, path.duration))
        v = [x / scale for x in v]
        a = [x / scale**2 for x in a]
        pts.append(TrajectoryPoint(k * 0.01, tuple(q), tuple(v), tuple(a)))
    return Trajectory(model_id, tuple(f"joint_{i + 1}" for i in range(6)), tuple(pts))


def bench_check() -> None:
    x = np.random.default_rng(0).random((45_000, 6))
    t0 = time.perf_counter()
    for _ in range(50):
        np.abs(x).max(axis=0)
    print(
        f"reference (how loaded the box is): abs().max() of 45,000 x 6 doubles "
        f"{(time.perf_counter() - t0) / 50 * 1e3:.2f} ms"
    )
    model = bus_model("mod6-bench", SIX)
    for points, runs in ((1_000, 200), (45_000, 10)):
        traj = _six_joint(points)
        for hz in (100.0, 250.0):  # points on every cycle, or interpolated between
            period = 1.0 / hz
            check_trajectory(model, traj, [0.0] * 6, period)  # accepted (it raises otherwise)
            times = []
            for _ in range(runs):
                t0 = time.perf_counter()
                check_trajectory(model, traj, [0.0] * 6, period)
                times.append(time.perf_counter() - t0)
            ms = np.array(times) * 1e3
            print(
                f"check of {len(traj.points)} points x 6 joints at {hz:g} Hz: median "
                f"{np.median(ms):.2f} ms, max {ms.max():.2f} ms ({runs} runs, accepted)"
            )


def bench_loop_during_check() -> None:
    for interval in (0.005, 0.0005):  # Python's default GIL switch interval, and a tenth
        sys.setswitchinterval(interval)
        _loop_during_check(f"switch interval {interval * 1e3:g} ms")
    sys.setswitchinterval(0.005)


def _loop_during_check(label: str) -> None:
    """The timing loop of a bus (no drives: its cycles still run) while 45,000 points are
    checked on another thread, as BusService does; and for as long without a check."""
    bus = ActuatorBus(
        can.Bus(interface="virtual", channel=f"bench-{time.monotonic_ns()}"),
        lambda _: None,
        lambda _: None,
        BusOptions(cycle_hz=100.0),
    ).start()
    model = bus_model("mod6-bench", SIX)
    traj = _six_joint(45_000)
    time.sleep(0.5)
    stats = bus.loop.stats
    elapsed = 0.0
    for what in ("20 checks of 45,000 points", "no check (baseline)"):
        missed0, cycles0 = stats.missed, stats.cycles
        t0 = time.perf_counter()
        if elapsed:
            time.sleep(elapsed)
        else:
            worker = threading.Thread(
                target=lambda: [check_trajectory(model, traj, [0.0] * 6, 0.01) for _ in range(20)]
            )
            worker.start()
            worker.join()
        elapsed = time.perf_counter() - t0
        n = stats.cycles - cycles0
        late = stats.lateness_us()[-n:] if n else np.zeros(1)
        print(
            f"timing loop, {label}, {what} ({elapsed:.2f} s): {n} cycles, "
            f"{stats.missed - missed0} missed, lateness p99 "
            f"{np.percentile(late, 99) / 1e3:.2f} ms, max {late.max() / 1e3:.2f} ms"
        )
    bus.close()


def bench_planned_slack() -> None:
    sys.path.insert(0, str(REPO / "bench"))
    from bench_planner import random_valid

    from common.fabric.exceptions import PlanningError
    from common.model.scene import farm_cell_scene
    from services.planner.collision import CollisionChecker
    from services.planner.model import model_from_sequence
    from services.planner.motion import PlanOptions, plan_motion

    worst = {hz: np.zeros(3) for hz in (100.0, 200.0, 250.0, 500.0)}
    count = 0
    for seq in ("H1-L3(pivot=90,port=45)-L1", SIX):
        pm = model_from_sequence(seq)
        checker = CollisionChecker(pm, farm_cell_scene())
        rng = np.random.default_rng(3)
        model = bus_model(pm.model_id, seq)
        wide = tuple(
            dataclasses.replace(
                lim,
                velocity_rad_s=lim.velocity_rad_s * 10,
                acceleration_rad_s2=lim.acceleration_rad_s2 * 10,
                jerk_rad_s3=lim.jerk_rad_s3 * 10,
            )
            for lim in model.limits
        )
        loose = dataclasses.replace(model, joint_names=tuple(pm.joint_names), limits=wide)
        bounds = np.array(
            [[x.velocity_rad_s, x.acceleration_rad_s2, x.jerk_rad_s3] for x in model.limits]
        )
        start = random_valid(pm, checker, rng)
        for k in range(15):
            try:
                tr = plan_motion(
                    pm, checker, start, random_valid(pm, checker, rng), PlanOptions(seed=k)
                )
            except PlanningError:
                continue
            count += 1
            for hz in worst:
                path = check_trajectory(loose, tr, tr.points[0].q, 1 / hz)
                s = np.concatenate([path.q[:1], path.q[:1], path.q, path.q[-1:], path.q[-1:]])
                d = [np.diff(s, n, axis=0) * hz**n for n in (1, 2, 3)]
                ratio = [np.max(np.abs(x) / bounds[:, i]) for i, x in enumerate(d)]
                worst[hz] = np.maximum(worst[hz], ratio)
            start = np.array(tr.points[-1].q)
    for hz, (v, a, j) in worst.items():
        print(
            f"{count} planned motions streamed at {hz:g} Hz: worst over the limit: velocity "
            f"{100 * (v - 1):+.4f} %, acceleration {100 * (a - 1):+.2f} %, jerk {100 * (j - 1):+.1f} %"
        )


def bench_false_losses(minutes: float) -> None:
    code = "import time\nend = time.monotonic() + %f\nwhile time.monotonic() < end: pass"
    busy = [
        subprocess.Popen([sys.executable, "-c", code % (minutes * 60 + 60)])
        for _ in range(os.cpu_count() or 2)
    ]
    moves = 0
    try:
        with start_router() as router, make_rig(router, "benchloss", "H1-L3(pivot=90)-L3") as rig:
            ready = wait_ready(rig, 30.0)
            t0 = time.monotonic()
            sign = 1.0
            while time.monotonic() - t0 < minutes * 60:
                q0 = list(rig.joint_state()["position"])
                goal = [q0[0] + 0.3 * sign, q0[1] - 0.2 * sign, q0[2] + 0.3 * sign]
                traj, path = ruckig_trajectory(ready.model_id, q0, goal, v_max=0.8, dt=0.01)
                t_sent = rig.send(traj)
                try:
                    rig.wait_status(
                        lambda s: s.state != "executing" and s.reason != "", 3.0, t_sent
                    )
                    rig.wait_status(
                        lambda s: s.state in ("idle", "fault"), path.duration + 10, t_sent
                    )
                except AssertionError:
                    pass
                if rig.status().state == "fault":
                    break
                moves += 1
                sign = -sign
            elapsed = time.monotonic() - t0
            with rig.lock:
                statuses = [s for t, s in rig.statuses if t > t0]
            stats = rig.service.bus.loop.stats
        losses = [s for s in statuses if "lost" in s.reason]
        cuts = {s.model_id for s in statuses} - {ready.model_id}
        print(
            f"{elapsed / 60:.1f} min at 100 Hz with {len(busy)} busy loops: {moves} motions, "
            f"{len(losses)} false module losses, {len(cuts)} chain cuts; "
            f"{stats.missed} cycles missed of {stats.cycles}"
        )
        for s in losses[:3]:
            print("   ", s.reason[:200])
    finally:
        for proc in busy:
            proc.kill()
            proc.wait()


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=10.0)
    parser.add_argument("--skip-load", action="store_true", help="skip the false-loss run")
    parser.add_argument("--issue20", action="store_true", help="run issue 20's repros too")
    parser.add_argument("--only", action="store_true", help="with --issue20: only those")
    parser.add_argument("--floods", type=int, default=5, help="stops under a flood, --issue20")
    args = parser.parse_args()
    print(time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), "load", os.getloadavg())
    if not args.only:
        bench_check()
        bench_loop_during_check()
        bench_planned_slack()
        if not args.skip_load:
            bench_false_losses(args.minutes)
    if args.issue20:
        sys.path.insert(0, str(REPO / "bench"))
        from bench_bus_issue20 import run_issue20

        run_issue20(args.floods)
    print("load", os.getloadavg())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
