"""Planner benchmark: random feasible queries in the farm cell, for a 3-DoF and a 6-DoF arm.

For each arm, 100 queries chained from the previous goal: every other goal is given as
joint angles, the others as a tool position (3 DoF) or a full tool pose (6 DoF) of a random
collision-free configuration, so IK is part of the measured time. Measured per query:

- success (a timed trajectory came back);
- plan + timing time: ``plan_motion`` wall time (IK, the direct path, the roadmap or OMPL,
  shortcutting, timing with collision checks of blends, RNEA torque check), with the
  checker (and so its roadmap) kept across the queries of an arm, as the service keeps it;
- duration against toppra's time-optimal parameterization of the same waypoints (a cubic
  spline through them, as toppra needs a smooth path) under the same velocity and
  acceleration limits, without jerk limits.

Run: ``python bench/bench_planner.py [--queries N] [--no-roadmap]``; prints a Markdown table.

``--cold-start N`` starts N processes at once on an empty numba cache directory, each
running ``python -m services.planner.warm`` (what the planner does when it starts), then N
more on the cache they left: one compiles, the others wait for its lock and load.

``--ready`` measures how long after modelgen's put of a new model the planner service
(in this process, on a router of its own) reports ``ready`` on ``status/planner``.

``--round-trip`` measures instead what a client sees: ``moirs up`` (simulator, discovery,
modelgen, planner) as a subprocess, and ``planner/plan`` queries over Zenoh, timed from the
query to the decoded reply, against the ``ik + planning + timing`` times the reply reports:
short joint goals (0.3-1 rad per joint, each from the last goal), decoded by the public
``request()`` (full schema validation of the reply) and as plain JSON; then seeded random
full-range joint goals in the farm cell, each from the last goal.
"""

from __future__ import annotations

import argparse
import functools
import gc
import json
import math
import operator
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import pinocchio as pin
import toppra as ta
import toppra.algorithm as ta_algo
import toppra.constraint as ta_constraint

from common.fabric.exceptions import PlanningError
from common.model.scene import farm_cell_scene
from services.planner.collision import CollisionChecker
from services.planner.escape import escape_padding
from services.planner.ik import PoseGoal
from services.planner.model import PlanningModel, model_from_sequence
from services.planner.motion import PlanOptions, plan_motion
from services.planner.warm import warm_up

ARMS = ("H1-L3(pivot=90,port=45)-L1", "H1-H4-H4-L1-L4-L2")


def toppra_duration(pm: PlanningModel, waypoints: np.ndarray) -> float:
    """Time-optimal duration along a cubic spline through the waypoints (v and a limits)."""
    chord = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(waypoints, axis=0), axis=1))])
    path = ta.SplineInterpolator(chord / chord[-1], waypoints, bc_type="clamped")
    v, a = pm.limits.velocity_rad_s, pm.limits.acceleration_rad_s2
    constraints = [
        ta_constraint.JointVelocityConstraint(np.c_[-v, v]),
        ta_constraint.JointAccelerationConstraint(np.c_[-a, a]),
    ]
    instance = ta_algo.TOPPRA(
        constraints, path, gridpoints=np.linspace(0, 1, 401), parametrizer="ParametrizeConstAccel"
    )
    trajectory = instance.compute_trajectory(0.0, 0.0)
    if trajectory is None:
        raise RuntimeError("toppra failed")
    return float(trajectory.duration)


def random_valid(
    pm: PlanningModel, checker: CollisionChecker, rng: np.random.Generator
) -> np.ndarray:
    while True:
        q = rng.uniform(pm.limits.lower_rad, pm.limits.upper_rad)
        if checker.is_valid(q):
            return q


def run_arm(sequence: str, queries: int, seed: int, roadmap: bool = True) -> dict[str, Any]:
    pm = model_from_sequence(sequence)
    checker = CollisionChecker(pm, farm_cell_scene())
    # As the service starts: compiled loops loaded, then everything alive frozen for the GC.
    warm_up(pm)
    gc.freeze()
    rng = np.random.default_rng(seed)
    data = pm.model.createData()
    start = random_valid(pm, checker, rng)
    times, cpu, ratios, failures, planners, stops = [], [], [], [], [], []
    for k in range(queries):
        q_goal = random_valid(pm, checker, rng)
        goal: np.ndarray | PoseGoal = q_goal
        if k % 2:
            pin.framesForwardKinematics(pm.model, data, q_goal)
            oMt = data.oMf[pm.tool_frame_id]
            rotation = oMt.rotation.copy() if pm.nq >= 6 else None
            goal = PoseGoal(oMt.translation.copy(), rotation)
        t0, c0 = time.perf_counter(), time.thread_time()
        try:
            reply = plan_motion(
                pm, checker, start, goal, PlanOptions(seed=k, timeout_s=10.0, roadmap=roadmap)
            )
        except PlanningError as exc:
            failures.append(f"query {k}: {exc.kind}: {exc}")
            continue
        times.append(time.perf_counter() - t0)
        cpu.append(time.thread_time() - c0)
        stats = reply.stats or {}
        planners.append(stats["planner"])
        stops.append((stats["stops"], stats["waypoints"] - 2))
        ratios.append(stats["duration_s"] / toppra_duration(pm, np.array(stats["path"])))
        start = np.array(reply.points[-1].q)
    times_ms = np.array(times) * 1e3
    inner = sum(n for _, n in stops)
    return {
        "arm": sequence,
        "success": f"{len(times)}/{queries}",
        "median_ms": float(np.median(times_ms)),
        "p95_ms": float(np.percentile(times_ms, 95)),
        "max_ms": float(np.max(times_ms)),
        "cpu_median_ms": float(np.median(cpu)) * 1e3,
        "cpu_p95_ms": float(np.percentile(cpu, 95)) * 1e3,
        "paths": "/".join(
            str(planners.count(kind)) for kind in ("direct", "roadmap", "RRTConnect")
        ),
        "ratio_median": statistics.median(ratios),
        "ratio_p95": float(np.percentile(ratios, 95)),
        "ratio_max": max(ratios),
        "stopped": f"{sum(s for s, _ in stops)}/{inner}",
        "failures": failures,
    }


def padding_starts(queries: int, seed: int) -> int:
    """Plans from starts inside the padding (not in contact) to random goals (issue 12)."""
    print(
        "| arm | success | plan+timing median | p95 | CPU median | CPU p95 "
        "| escape alone, CPU median | p95 |\n|---|---|---|---|---|---|---|---|"
    )
    for sequence in ARMS:
        pm = model_from_sequence(sequence)
        checker = CollisionChecker(pm, farm_cell_scene())
        rng = np.random.default_rng(seed)
        wall: list[float] = []
        cpu: list[float] = []
        escape: list[float] = []
        ok = 0
        while len(wall) < queries:
            q = rng.uniform(pm.limits.lower_rad, pm.limits.upper_rad)
            if not -0.004 < checker.clearance(q) <= 0.0 or any(d <= 0 for _, d in checker.near(q)):
                continue
            goal = random_valid(pm, checker, rng)
            c0 = time.thread_time()
            escape_padding(checker, q, goal)
            escape.append(time.thread_time() - c0)
            t0, c0 = time.perf_counter(), time.thread_time()
            try:
                plan_motion(pm, checker, q, goal, PlanOptions(seed=len(wall), timeout_s=10.0))
                ok += 1
            except PlanningError as exc:
                print(f"  - {exc.kind}: {exc}")
            wall.append(time.perf_counter() - t0)
            cpu.append(time.thread_time() - c0)
        w, c = np.array(wall) * 1e3, np.array(cpu) * 1e3
        print(f"| `{sequence}` | {ok}/{queries} | {np.median(w):.1f} ms | {np.percentile(w, 95):.1f} ms "
              f"| {np.median(c):.1f} ms | {np.percentile(c, 95):.1f} ms "
              f"| {np.median(escape) * 1e3:.1f} ms | {np.percentile(escape, 95) * 1e3:.1f} ms |")  # fmt: skip
    return 0


def _round_trip(session: Any, body: dict[str, Any], decode: bool) -> tuple[float, dict[str, Any]]:
    """(round trip s, reply stats) of one plan request; ``decode``: the public ``request()``."""
    from common.fabric import keys
    from common.fabric.messages import PlanRequest, Trajectory
    from common.fabric.service import request

    message = PlanRequest.from_dict(body)
    payload = message.to_json()
    t0 = time.perf_counter()
    if decode:
        stats = dict(
            request(session, keys.planner_plan(), Trajectory, message, timeout_s=30).stats or {}
        )
        return time.perf_counter() - t0, stats
    reply = next(iter(session.get(keys.planner_plan(), payload=payload, timeout=30)))
    if reply.ok is None:
        raise PlanningError("internal", reply.err.payload.to_bytes().decode())
    stats = json.loads(reply.ok.payload.to_bytes())["stats"]
    return time.perf_counter() - t0, stats


def round_trips(queries: int, seed: int) -> int:
    from common.fabric import keys
    from common.fabric.messages import Scene
    from common.fabric.service import ReplyError, put, request
    from moirs.harness import UpProcess

    with (
        tempfile.TemporaryDirectory() as log,
        UpProcess(Path(log), only=("sim", "discovery", "modelgen", "planner")) as up,
    ):
        info = up.wait_info(lambda i: i["dof"] == 3, 120)
        pm = model_from_sequence(info["sequence"])
        free = CollisionChecker(pm)
        rng = np.random.default_rng(seed)
        start = np.zeros(pm.nq)
        deadline = time.monotonic() + 120
        while True:  # until the planner has loaded the model (and its compiled loops)
            try:
                _round_trip(
                    up.session, {"goal": {"joints": [0.1] * pm.nq}, "start": [0.0] * pm.nq}, True
                )
                break
            except (PlanningError, ReplyError):
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.2)
        print(
            f"# planner/plan round trip over Zenoh, {info['sequence']}, load average "
            f"{os.getloadavg()[0]:.2f}\n"
        )
        print(
            "| goals | decoded by | round trip median | p95 | ik+planning+timing median "
            "| p95 | median of round trip - (1.5 x inside + 2 ms) |"
        )
        print("|---|---|---|---|---|---|---|")
        for decode in (False, True):
            rows: list[tuple[float, float]] = []
            while len(rows) < queries:
                goal = np.clip(start + rng.choice([-1, 1], pm.nq) * rng.uniform(0.3, 1.0, pm.nq),
                               pm.limits.lower_rad, pm.limits.upper_rad)  # fmt: skip
                if not free.is_valid(goal) or not free.motion_valid(start, goal):
                    continue
                body = {"goal": {"joints": goal.tolist()}, "start": start.tolist()}
                rt, stats = _round_trip(up.session, body, decode)
                inner = stats["ik_time_s"] + stats["planning_time_s"] + stats["timing_time_s"]
                rows.append((rt, inner))
                start = goal
            a = np.array(rows) * 1e3
            over = a[:, 0] - (1.5 * a[:, 1] + 2.0)
            print(f"| short joint goals (direct) | {'request()' if decode else 'json.loads'} "
                  f"| {np.median(a[:, 0]):.1f} ms | {np.percentile(a[:, 0], 95):.1f} ms "
                  f"| {np.median(a[:, 1]):.1f} ms | {np.percentile(a[:, 1], 95):.1f} ms "
                  f"| {np.median(over):+.1f} ms |")  # fmt: skip
        scene = farm_cell_scene()
        put(up.session, keys.scene(), scene)
        while request(up.session, keys.scene(), Scene, timeout_s=5).obstacles != scene.obstacles:
            time.sleep(0.05)
        farm = CollisionChecker(pm, scene)
        rows, start = [], np.zeros(pm.nq)
        while not farm.is_valid(start):
            start = rng.uniform(pm.limits.lower_rad, pm.limits.upper_rad)
        for k in range(queries):
            goal = random_valid(pm, farm, rng)
            body = {
                "goal": {"joints": goal.tolist()},
                "start": start.tolist(),
                "options": {"seed": k},
            }
            rt, stats = _round_trip(up.session, body, True)
            inner = stats["ik_time_s"] + stats["planning_time_s"] + stats["timing_time_s"]
            rows.append((rt, inner))
            start = goal
        a = np.array(rows) * 1e3
        over = a[:, 0] - (1.5 * a[:, 1] + 2.0)
        print(f"| random full-range goals, farm cell | request() | {np.median(a[:, 0]):.1f} ms "
              f"| {np.percentile(a[:, 0], 95):.1f} ms | {np.median(a[:, 1]):.1f} ms "
              f"| {np.percentile(a[:, 1], 95):.1f} ms | {np.median(over):+.1f} ms |")  # fmt: skip
    print(f"\nload average {os.getloadavg()[0]:.2f} at the end")
    return 0


def cold_start(processes: int) -> int:
    """N processes warm up together on an empty numba cache, then N on the full one."""
    import subprocess

    with tempfile.TemporaryDirectory() as cache:
        env = {**os.environ, "MOIRS_NUMBA_CACHE_DIR": cache}
        repo = str(Path(__file__).resolve().parents[1])
        for round_ in ("empty cache", "cache on disk"):
            print(f"# {processes} processes at once, {round_}, load {os.getloadavg()[0]:.1f}")
            t0 = time.perf_counter()
            children = [
                subprocess.Popen(
                    [sys.executable, "-m", "services.planner.warm"],
                    cwd=repo,
                    env=env,
                    stdout=subprocess.PIPE,
                    text=True,
                )
                for _ in range(processes)
            ]
            for child in children:
                out, _ = child.communicate()
                print(f"  after {time.perf_counter() - t0:6.1f} s: {out.strip()}")
    return 0


def ready_after_publish(rounds: int) -> int:
    """Publish ``rounds`` models in turn (as modelgen does) and time each until the planner
    reports ``ready`` on it."""
    import threading

    import zenoh

    from common.fabric import keys
    from common.fabric.messages import JSON_ENCODING, ServiceStatus
    from common.fabric.service import Service
    from common.fabric.zenoh_conf import start_router
    from common.model.sequence import parse_sequence
    from services.modelgen.service import build_published
    from services.planner.service import Planner

    robot = "benchready"
    arms = ("H1-L3(pivot=90,port=45)-L1", "H1-H4-H4-L1-L4-L2", "H1-H4(pivot=90)-L4(port=30)")
    models = [build_published(parse_sequence(a), robot) for a in arms]  # modelgen's own
    with start_router(port=24417) as router:
        planner_session = zenoh.open(router.client_config())
        gen_session = zenoh.open(router.client_config())
        with (
            Service(planner_session, robot, "planner", handle_signals=False) as svc,
            Service(gen_session, robot, "modelgen", handle_signals=False) as gen,
        ):
            t_start = time.perf_counter()
            planner = Planner(svc)
            planner.start()
            latest = gen.latest(f"{keys.prefix(robot)}/model/*")
            ready: dict[str, float] = {}
            changed = threading.Condition()

            def on_status(sample: zenoh.Sample) -> None:
                status = ServiceStatus.from_json(sample.payload.to_bytes())
                if status.state == "ready" and status.model_id is not None:
                    with changed:
                        ready.setdefault(status.model_id, time.perf_counter())
                        changed.notify_all()

            sub = gen_session.declare_subscriber(keys.service_status(robot, "planner"), on_status)
            print(f"# planner ready after modelgen's put, load {os.getloadavg()[0]:.1f}\n")
            for k in range(rounds):
                model = models[k % len(models)]
                ready.pop(model.model_id, None)
                prefix = keys.prefix(robot)
                t0 = time.perf_counter()
                latest.publish(
                    {
                        f"{prefix}/model/urdf": (model.urdf, "application/xml"),
                        f"{prefix}/model/srdf": (model.srdf, "application/xml"),
                        f"{prefix}/model/limits": (model.limits_yaml, "application/yaml"),
                        keys.model_info(robot): (model.info_json, JSON_ENCODING),
                    }
                )
                with changed:
                    changed.wait_for(
                        functools.partial(operator.contains, ready, model.model_id), 120
                    )
                took = ready.get(model.model_id, math.inf) - t0
                first = " (first model: includes the start and warm-up)" if k == 0 else ""
                since = f", {ready[model.model_id] - t_start:.2f} s after start" if k == 0 else ""
                print(f"  {model.sequence} -> ready in {took * 1e3:7.1f} ms{first}{since}")
            sub.undeclare()
        planner_session.close()
        gen_session.close()
    print(f"\nload average {os.getloadavg()[0]:.2f} at the end")
    return 0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--queries", type=int, default=100)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument(
        "--no-roadmap", action="store_true", help="OMPL right after the straight segment"
    )
    parser.add_argument(
        "--round-trip", action="store_true", help="planner/plan over Zenoh against moirs up"
    )
    parser.add_argument(
        "--padding-starts", action="store_true", help="plans from starts inside the padding"
    )
    parser.add_argument(
        "--cold-start", type=int, metavar="N", help="N processes warm up on an empty cache"
    )
    parser.add_argument(
        "--ready", action="store_true", help="model put -> planner ready on status/planner"
    )
    args = parser.parse_args()
    if args.cold_start:
        return cold_start(args.cold_start)
    if args.ready:
        return ready_after_publish(min(args.queries, 12))
    if args.round_trip:
        return round_trips(min(args.queries, 60), args.seed)
    if args.padding_starts:
        return padding_starts(min(args.queries, 40), args.seed)
    ta.setup_logging("WARNING")
    print(
        f"# planner benchmark, {platform.machine()}, {time.strftime('%Y-%m-%d')}, "
        f"{args.queries} queries per arm, farm-cell scene, load average "
        f"{os.getloadavg()[0]:.2f} at the start\n"
    )
    print(
        "| arm | success | plan+timing median | p95 | max | CPU median | CPU p95 "
        "| direct/roadmap/OMPL paths | duration / toppra median | p95 | max "
        "| blended waypoints stopped |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    failed = False
    for sequence in ARMS:
        r = run_arm(sequence, args.queries, args.seed, roadmap=not args.no_roadmap)
        print(
            f"| `{r['arm']}` | {r['success']} | {r['median_ms']:.1f} ms | {r['p95_ms']:.1f} ms "
            f"| {r['max_ms']:.0f} ms | {r['cpu_median_ms']:.1f} ms | {r['cpu_p95_ms']:.1f} ms "
            f"| {r['paths']} | {r['ratio_median']:.3f} "
            f"| {r['ratio_p95']:.3f} | {r['ratio_max']:.3f} | {r['stopped']} |"
        )
        for line in r["failures"]:
            print(f"  - {line}")
            failed = True
    print(f"\nload average {os.getloadavg()[0]:.2f} at the end")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
