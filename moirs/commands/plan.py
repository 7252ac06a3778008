"""``moirs plan (--joints ... | --position x,y,z | --target NAME) [--execute] [--scene FILE]``.

A Zenoh client of the planner: optionally puts a scene on ``moirs/{robot}/scene`` (and waits
until the planner serves it), queries ``moirs/{robot}/planner/plan`` and prints the result.
With ``--execute`` the planner hands the plan to the actuator bus, the reply says what the
bus said, and, as MoveIt's execute does, the command returns when the motion has ended:
done (exit 0), stopped (5) or fault (6); refused by the bus is 3 (see :mod:`moirs.exits`).
``--no-wait`` returns at the bus's acceptance. Ctrl-C while the arm moves stops it
(``bus/stop``) and exits 130.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from typing import Any

from common.fabric.cli_types import add_degrees_flag, add_joint_values, numbers
from common.fabric.exceptions import MoirsError
from moirs.exits import ExitCode, Refused

__all__ = ["add_arguments", "run"]

#: exit code per motion outcome
_OUTCOME_CODES = {"done": ExitCode.OK, "stopped": ExitCode.STOPPED, "fault": ExitCode.FAULT}


def add_reply_timeout(parser: argparse.ArgumentParser, default_s: float) -> None:
    """``--reply-timeout S``, and its old name ``--wait S`` (kept working)."""
    from common.fabric.cli_types import number

    parser.add_argument(
        "--reply-timeout",
        "--wait",
        dest="reply_timeout",
        type=number("reply timeout", "s", minimum=0, exclusive_minimum=True),
        default=default_s,
        metavar="S",
        help=f"give up on a reply after S seconds (default {default_s:g}; --wait is its old name)",
    )


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from common.fabric.zenoh_conf import add_zenoh_arguments

    goal = parser.add_mutually_exclusive_group(required=True)
    add_joint_values(goal, "--joints", "--q", help="goal joint angles")
    goal.add_argument(
        "--position", type=numbers("--position", "m"), metavar="X,Y,Z", help="goal tool position, m"
    )
    goal.add_argument("--target", metavar="NAME", help="a named target of --scene, e.g. plant_2")
    parser.add_argument(
        "--orientation",
        type=numbers("--orientation"),
        metavar="X,Y,Z,W",
        help="with --position/--target on a 6-DoF arm: tool orientation quaternion",
    )
    add_degrees_flag(parser, "--joints", "--start")
    add_joint_values(parser, "--start", help="start joint angles (default: the last joint states)")
    parser.add_argument(
        "--scene",
        metavar="FILE",
        help="put this scene JSON first ('farm_cell' for the shipped example)",
    )
    parser.add_argument(
        "--execute",
        action="store_true",
        help="hand the plan to the actuator bus and wait for the motion's end (done, stopped, "
        "fault)",
    )
    parser.add_argument(
        "--no-wait",
        action="store_true",
        help="with --execute: return once the bus has accepted the plan",
    )
    parser.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    parser.add_argument("--payload", type=float, default=0.0, help="payload mass, kg")
    parser.add_argument("--planner", default=None, help="OMPL planner (default RRTConnect)")
    parser.add_argument("--timeout", type=float, default=None, help="planning time limit, s")
    parser.add_argument("--padding", type=float, default=None, help="obstacle padding, m")
    parser.add_argument("--model-id", default=None, help="refuse to plan for another model")
    parser.add_argument(
        "--json",
        action="store_true",
        help="print the reply as JSON (with --execute, and the motion's end under 'motion'); "
        "an error as JSON too",
    )
    add_reply_timeout(parser, 10.0)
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


def _summary(reply: Any) -> str:
    stats = dict(reply.stats or {})
    points = reply.points
    goal = points[-1].q
    lines = [
        f"model {reply.model_id}: {stats.get('planner')} path with {stats.get('waypoints')} "
        f"waypoints, {stats.get('path_length_rad', 0.0):.3f} rad long",
        f"  planned in {1e3 * stats.get('planning_time_s', 0.0):.1f} ms, timed in "
        f"{1e3 * stats.get('timing_time_s', 0.0):.1f} ms; {len(points)} points",
        f"  duration {stats.get('duration_s', 0.0):.3f} s, stops at {stats.get('stops', 0)} "
        f"inner waypoints, time scale {stats.get('time_scale', 1.0):.2f}, "
        f"max torque {100 * stats.get('max_torque_ratio', 0.0):.0f} % of peak",
        "  goal: "
        + ", ".join(f"{n}={q:+.4f} rad" for n, q in zip(reply.joint_names, goal, strict=True)),
    ]
    if stats.get("executed"):
        said = dict(stats.get("bus") or {}).get("reason")
        lines.append(
            "  sent to bus/trajectory: the actuator bus accepted it"
            + (f" ({said})" if said else "")
        )
    return "\n".join(lines)


def _open(args: argparse.Namespace) -> Any:
    # Zenoh and the session only (0.15 s): no router fails now, before the heavy imports.
    import zenoh

    from common.fabric.session import open_client
    from common.fabric.zenoh_conf import zenoh_config_from_args

    zenoh.init_log_from_env_or("error")
    return open_client(zenoh_config_from_args(args))


def _stop(session: Any, robot: str, reason: str) -> None:
    from common.fabric import keys
    from common.fabric.messages import Stop
    from common.fabric.service import put

    put(session, keys.bus_stop(robot), Stop(reason=reason))
    print("moirs plan: stopping the arm (bus/stop)", file=sys.stderr, flush=True)


def _wait_for_end(watch: Any, reply: Any, args: argparse.Namespace) -> Any:
    """Follow the accepted motion to its end, with progress past 2 s; Ctrl-C stops the arm."""
    from moirs.progress import Progress

    duration_s = float((reply.stats or {}).get("duration_s", 0.0))
    print(
        f"moirs plan: executing {duration_s:.1f} s of motion; waiting for its end",
        file=sys.stderr,
        flush=True,
    )
    # a bar (or a line every few seconds) only for a motion long enough to need one
    with Progress("moirs plan", "s of motion", round(duration_s, 1), enabled=duration_s > 2) as bar:
        return watch.wait(duration_s, args.reply_timeout, lambda t: bar.update(round(t, 1)))


def run(args: argparse.Namespace) -> int:
    if args.no_wait and not args.execute:
        raise MoirsError("--no-wait only means something with --execute")
    with _open(args) as session:
        from common.fabric import keys
        from common.fabric.messages import PlanRequest, Trajectory
        from common.fabric.service import ReplyError, request
        from common.model.scene import farm_cell_scene, load_scene
        from services.actuator_bus.client import MotionWatch

        scene = None
        if args.scene is not None:
            scene = farm_cell_scene() if args.scene == "farm_cell" else load_scene(args.scene)
        plan_request = PlanRequest.from_dict(_request(args, scene))
        if scene is not None:
            _put_scene(session, args.robot, scene, args.reply_timeout)
        # Statuses from before the plan goes out: a short motion may end before the reply.
        watch = MotionWatch(session, args.robot) if args.execute and not args.no_wait else None
        try:
            # Ctrl-C from here on may leave a motion behind (the planner hands the plan to the
            # bus even if we are gone): stop the arm, then end.
            try:
                reply = request(
                    session,
                    keys.planner_plan(args.robot),
                    Trajectory,
                    plan_request,
                    timeout_s=args.reply_timeout,
                )
            except ReplyError as exc:
                if exc.kind == "timeout":
                    raise  # its own line: no planner answered, is it running?
                raise Refused(exc.kind, f"planner: {exc}") from None
            stats = dict(reply.stats or {})
            bus = dict(stats.get("bus") or {})
            doc = reply.to_dict()
            if args.execute and not stats.get("executed"):
                # the plan is fine, the bus would not move it: say why, and fail
                if not args.json:
                    print(_summary(reply))
                reason = bus.get("reason") or "the planner did not report the bus's answer"
                raise Refused("bus_refused", f"the actuator bus refused the plan: {reason}", bus)
            end = None
            if watch is not None:
                if not args.json:
                    print(_summary(reply), flush=True)
                end = _wait_for_end(watch, reply, args)
                doc["motion"] = end.to_dict()
        except KeyboardInterrupt:
            if args.execute:
                _stop(session, args.robot, "moirs plan interrupted (Ctrl-C)")
            raise
        finally:
            if watch is not None:
                watch.close()
    if args.json:
        print(json.dumps(doc))
    elif end is None:
        print(_summary(reply))
    if end is None:
        return ExitCode.OK
    if end.outcome == "done":
        if not args.json:
            print(f"  motion done in {end.elapsed_s:.2f} s")
        return ExitCode.OK
    print(f"moirs plan: the motion ended in {end.outcome}: {end.reason}", file=sys.stderr)
    return _OUTCOME_CODES[end.outcome]
