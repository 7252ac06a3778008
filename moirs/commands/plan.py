"""``moirs plan (--joints ... | --position x,y,z | --target NAME) [--execute] [--scene FILE]``.

A Zenoh client of the planner: optionally puts a scene on ``moirs/{robot}/scene`` (and waits
until the planner serves it), queries ``moirs/{robot}/planner/plan`` and prints the result.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time

from common.fabric.exceptions import MoirsError

__all__ = ["add_arguments", "run"]


def _floats(text: str) -> list[float]:
    try:
        values = [float(v) for v in text.replace(",", " ").split()]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"{text!r}: expected numbers separated by commas"
        ) from None
    if not values or not all(math.isfinite(v) for v in values):
        raise argparse.ArgumentTypeError(f"{text!r}: expected finite numbers")
    return values


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from common.fabric.zenoh_conf import add_zenoh_arguments

    goal = parser.add_mutually_exclusive_group(required=True)
    goal.add_argument("--joints", type=_floats, metavar="Q1,Q2,...", help="goal joint angles")
    goal.add_argument("--position", type=_floats, metavar="X,Y,Z", help="goal tool position, m")
    goal.add_argument("--target", metavar="NAME", help="a named target of --scene, e.g. plant_2")
    parser.add_argument(
        "--orientation",
        type=_floats,
        metavar="X,Y,Z,W",
        help="with --position/--target on a 6-DoF arm: tool orientation quaternion",
    )
    parser.add_argument("--deg", action="store_true", help="--joints and --start in degrees")
    parser.add_argument(
        "--start",
        type=_floats,
        metavar="Q1,Q2,...",
        help="start joint angles (default: the last bus/joint_states)",
    )
    parser.add_argument(
        "--scene",
        metavar="FILE",
        help="put this scene JSON first ('farm_cell' for the shipped example)",
    )
    parser.add_argument("--execute", action="store_true", help="put the plan on bus/trajectory")
    parser.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    parser.add_argument("--payload", type=float, default=0.0, help="payload mass, kg")
    parser.add_argument("--planner", default=None, help="OMPL planner (default RRTConnect)")
    parser.add_argument("--timeout", type=float, default=None, help="planning time limit, s")
    parser.add_argument("--padding", type=float, default=None, help="obstacle padding, m")
    parser.add_argument("--model-id", default=None, help="refuse to plan for another model")
    parser.add_argument("--json", action="store_true", help="print the raw reply JSON")
    parser.add_argument("--wait", type=float, default=10.0, help="reply timeout, s (default 10)")
    add_zenoh_arguments(parser)


def _request(args: argparse.Namespace, scene: object | None) -> dict[str, object]:
    from common.model.scene import scene_targets

    scale = math.pi / 180 if args.deg else 1.0
    goal: dict[str, object]
    if args.joints is not None:
        goal = {"joints": [v * scale for v in args.joints]}
    else:
        if args.target is not None:
            if scene is None:
                raise MoirsError("--target needs --scene (the file that names the targets)")
            targets = scene_targets(scene)  # type: ignore[arg-type]
            if args.target not in targets:
                raise MoirsError(f"target {args.target!r} is not in the scene: {sorted(targets)}")
            position = targets[args.target].tolist()
        else:
            position = args.position
        if len(position) != 3:
            raise MoirsError(f"--position needs 3 values x,y,z (m), got {len(position)}")
        goal = {"position": position}
        if args.orientation is not None:
            if len(args.orientation) != 4:
                raise MoirsError("--orientation needs 4 values x,y,z,w")
            goal["orientation"] = args.orientation
    request: dict[str, object] = {"goal": goal, "execute": bool(args.execute)}
    if args.start is not None:
        request["start"] = [v * scale for v in args.start]
    if args.payload:
        request["payload"] = args.payload
    if args.model_id:
        request["model_id"] = args.model_id
    options: dict[str, object] = {"seed": args.seed}
    for name in ("planner", "timeout", "padding"):
        if getattr(args, name) is not None:
            options[name] = getattr(args, name)
    request["options"] = options
    return request


def _put_scene(session: object, robot: str, scene: object, timeout_s: float) -> None:
    from common.fabric import keys
    from common.fabric.messages import Scene
    from common.fabric.service import NoAnswerError, ReplyError, put, request

    put(session, keys.scene(robot), scene)  # type: ignore[arg-type]
    deadline = time.monotonic() + timeout_s
    while True:  # a put and a later query may race: wait until the planner has it
        try:
            served = request(session, keys.scene(robot), Scene, timeout_s=1.0)  # type: ignore[arg-type]
            if served.obstacles == scene.obstacles:  # type: ignore[attr-defined]
                return
        except ReplyError:
            pass
        if time.monotonic() > deadline:
            raise NoAnswerError(
                f"the planner did not take the scene on {keys.scene(robot)} within "
                f"{timeout_s:g} s: is the planner running? (`moirs up` starts it)"
            )
        time.sleep(0.05)


def _summary(reply: object) -> str:
    stats = dict(reply.stats or {})  # type: ignore[attr-defined]
    points = reply.points  # type: ignore[attr-defined]
    names = reply.joint_names  # type: ignore[attr-defined]
    goal = points[-1].q
    lines = [
        f"model {reply.model_id}: {stats.get('planner')} path with {stats.get('waypoints')} "  # type: ignore[attr-defined]
        f"waypoints, {stats.get('path_length_rad', 0.0):.3f} rad long",
        f"  planned in {1e3 * stats.get('planning_time_s', 0.0):.1f} ms, timed in "
        f"{1e3 * stats.get('timing_time_s', 0.0):.1f} ms; {len(points)} points",
        f"  duration {stats.get('duration_s', 0.0):.3f} s, stops at {stats.get('stops', 0)} "
        f"inner waypoints, time scale {stats.get('time_scale', 1.0):.2f}, "
        f"max torque {100 * stats.get('max_torque_ratio', 0.0):.0f} % of peak",
        "  goal: " + ", ".join(f"{n}={q:+.4f} rad" for n, q in zip(names, goal, strict=True)),
    ]
    if stats.get("executed"):
        lines.append("  sent to bus/trajectory: the actuator bus accepted it")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    import zenoh

    from common.fabric import keys
    from common.fabric.messages import PlanRequest, Trajectory
    from common.fabric.service import NoAnswerError, ReplyError, open_client, request
    from common.fabric.zenoh_conf import zenoh_config_from_args
    from common.model.scene import farm_cell_scene, load_scene

    scene = None
    if args.scene is not None:
        scene = farm_cell_scene() if args.scene == "farm_cell" else load_scene(args.scene)
    plan_request = PlanRequest.from_dict(_request(args, scene))
    zenoh.init_log_from_env_or("error")
    with open_client(zenoh_config_from_args(args)) as session:
        if scene is not None:
            _put_scene(session, args.robot, scene, args.wait)
        try:
            reply = request(
                session,
                keys.planner_plan(args.robot),
                Trajectory,
                plan_request,
                timeout_s=args.wait,
            )
        except NoAnswerError:
            raise  # its own line: no planner answered, is it running?
        except ReplyError as exc:
            raise MoirsError(f"planner: {exc}") from None
    if args.json:
        print(json.dumps(reply.to_dict()))
    else:
        print(_summary(reply))
    bus = dict((reply.stats or {}).get("bus") or {})
    if args.execute and not (reply.stats or {}).get("executed"):
        # the plan is fine, the bus would not move it: say why, and fail
        reason = bus.get("reason") or "the planner did not report the bus's answer"
        print(f"moirs plan: the actuator bus refused the plan: {reason}", file=sys.stderr)
        return 1
    return 0
