"""``moirs design --scene FILE --inventory H:3,L:3,links:3``: the arm to build for a task.

Searches the assemblies the inventory and the assembly rules allow for the ones that reach
every target of the scene collision-free, within the actuators' torques at the payload, and
ranks them by a lexicographic cost: modules, then mass, then the timed tour of the targets
(``--objective`` reorders it). See docs/design.md. Exit status 0 when some arm is feasible,
4 when none is (the report then names the best arm and each missed target). While it
searches it says so on stderr: a bar on a terminal, a line every few seconds otherwise, with
the candidates evaluated and the best arm so far. Ctrl-C ends the workers and exits 130.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path
from typing import Any

from common.fabric.cli_types import number

__all__ = ["add_arguments", "run"]


def _numbers(text: str) -> list[float]:
    try:
        return [float(v) for v in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected comma-separated numbers") from None


def _angles(text: str) -> list[float]:
    try:
        return [float(v) for v in text.replace(",", " ").split()]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"{text!r}: expected angles in degrees, comma-separated"
        ) from None


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from common.fabric.zenoh_conf import add_zenoh_arguments
    from design.search import OBJECTIVES
    from moirs.commands.plug import add_plug_timeout

    parser.add_argument(
        "--scene",
        required=True,
        metavar="FILE",
        help="scene JSON with targets ('farm_cell' for the shipped example)",
    )
    parser.add_argument(
        "--inventory",
        required=True,
        metavar="H:3,L:3,links:3",
        help="modules on the shelf; optional twists:N caps the units with a non-zero twist",
    )
    parser.add_argument(
        "--targets",
        "--target",
        dest="targets",
        metavar="NAMES",
        help="comma-separated target names, in tour order (default: all the scene's)",
    )
    parser.add_argument(
        "--base",
        type=_numbers,
        metavar="X,Y,Z[,YAW]",
        help="the arm's base in the scene's frame: metres, and a yaw about z in degrees "
        "(default: the scene is in the base frame)",
    )
    parser.add_argument(
        "--payload",
        type=number("payload", "kg", minimum=0.0),
        default=0.0,
        metavar="KG",
        help="payload at the tool, kg (default 0)",
    )
    parser.add_argument(
        "--top", type=int, default=3, metavar="K", help="how many arms to rank (default 3)"
    )
    parser.add_argument(
        "--seed",
        type=int,
        default=0,
        metavar="N",
        help="seed of the IK, planner and GA (default 0)",
    )
    parser.add_argument(
        "--objective",
        default=",".join(OBJECTIVES),
        help=f"cost terms in priority order, from {', '.join(OBJECTIVES)} (default: %(default)s)",
    )
    parser.add_argument(
        "--custom-twists",
        action="store_true",
        help="also try twists off the hardware grid (pivot every 7.5° in -90..90°, port every 15°)",
    )
    parser.add_argument(
        "--pivots", type=_angles, metavar="DEG,...", help="pivot twists to try instead of the grid"
    )
    parser.add_argument(
        "--ports", type=_angles, metavar="DEG,...", help="port twists to try instead of the grid"
    )
    parser.add_argument(
        "--method",
        choices=("auto", "exhaustive", "ga"),
        default="auto",
        help="auto: exhaustive in classes up to --exhaustive-limit arms, GA above",
    )
    parser.add_argument(
        "--exhaustive-limit",
        type=int,
        default=2000,
        metavar="N",
        help="largest class searched exhaustively (default 2000)",
    )
    parser.add_argument(
        "--budget",
        type=int,
        default=2000,
        metavar="N",
        help="distinct arms the GA evaluates per class (default 2000)",
    )
    parser.add_argument(
        "--workers",
        type=int,
        default=None,
        metavar="N",
        help="worker processes (default: every core); results do not depend on it",
    )
    parser.add_argument("--json", action="store_true", help="print the report as JSON")
    parser.add_argument(
        "--render",
        type=Path,
        metavar="FILE",
        help="PNG of the best arm in the scene at its targets",
    )
    parser.add_argument(
        "--plug",
        action="store_true",
        help="reconfigure the running simulated chain (moirs up) to the best arm",
    )
    add_plug_timeout(parser, "with --plug: ")
    add_zenoh_arguments(parser)


def run(args: argparse.Namespace) -> int:
    from common.fabric.exceptions import MoirsError
    from common.model.scene import farm_cell_scene, load_scene
    from design.evaluate import Task, warm_up
    from design.inventory import parse_inventory, twist_choices
    from design.report import report_dict, report_text
    from design.search import SearchOptions, parse_objective, search
    from design.task import base_pose, scene_in_base, task_targets
    from moirs.commands._common import write_report
    from moirs.exits import ExitCode
    from moirs.progress import Progress, announce_if_slow

    if args.top < 1 or (args.workers is not None and args.workers < 1) or args.budget < 1:
        raise MoirsError(
            f"--top, --workers and --budget must be >= 1, got {args.top}, {args.workers}, "
            f"{args.budget}"
        )
    scene = farm_cell_scene() if args.scene == "farm_cell" else load_scene(args.scene)
    if args.base is not None:  # plan in the base frame, as moirs does everywhere
        scene = scene_in_base(scene, base_pose(args.base))
    names = [n.strip() for n in args.targets.split(",")] if args.targets else None
    task = Task(scene, task_targets(scene, names), payload_kg=args.payload, seed=args.seed)
    inventory = parse_inventory(args.inventory, task.catalogue)
    choices = twist_choices(
        task.catalogue, custom=args.custom_twists, pivots_deg=args.pivots, ports_deg=args.ports
    )
    bar = Progress("moirs design", "candidates")
    options = SearchOptions(
        top=args.top,
        seed=args.seed,
        workers=args.workers,
        objective=parse_objective(args.objective),
        exhaustive_limit=args.exhaustive_limit,
        budget=args.budget,
        choices=choices,
        method=args.method,
        progress=lambda label, done, total, note: bar.update(done, note, total=total, label=label),
    )
    with bar:
        bar.line(f"searching the assemblies of {inventory} for {len(task.targets)} targets")
        if (args.workers or os.cpu_count() or 1) > 1:
            with announce_if_slow(
                "moirs design: loading the compiled IK (the first run compiles it: about a minute)"
            ):
                warm_up(task)
        result = search(task, inventory, options)
    total_s = result.stats.get("total_s", 0.0)
    print(
        f"moirs design: {result.stats.get('evaluated', 0)} arms evaluated in {total_s:.1f} s",
        file=sys.stderr,
    )
    doc = report_dict(result, task, str(inventory), args.scene)
    if args.base is not None:  # what `moirs plan --scene` needs for this arm
        doc["base"] = args.base
        doc["scene_in_base"] = scene.to_dict()
    if result.feasible and args.render is not None:
        _render(args.render, doc["ranked"][0], scene)
    if result.feasible and args.plug:
        doc["plugged"] = _plug(args, doc["ranked"][0]["sequence"])
    write_report(doc, args.json, report_text)
    return ExitCode.OK if result.feasible else ExitCode.NO_SOLUTION


def _render(path: Path, arm: dict[str, Any], scene: Any) -> None:
    from common.model.sequence import parse_sequence
    from design.picture import render_design
    from viewer.raster import write_png

    posed = [t for t in arm["targets"] if t.get("q_rad") is not None and t.get("reached", True)]
    poses = [t["q_rad"] for t in posed]
    targets = {name: p.tolist() for name, p in scene_targets_of(scene).items()}
    picture = render_design(
        parse_sequence(str(arm["sequence"])),
        scene,
        poses,
        targets,
        pose_targets=[t["name"] for t in posed],
    )
    write_png(path, picture)
    print(f"wrote {path}", file=sys.stderr)


def scene_targets_of(scene: Any) -> dict[str, Any]:
    from common.model.scene import scene_targets

    return scene_targets(scene)


def _plug(args: argparse.Namespace, sequence: str) -> dict[str, object]:
    import zenoh

    from common.fabric.session import open_client
    from common.fabric.zenoh_conf import zenoh_config_from_args
    from moirs.commands.plug import plug

    zenoh.init_log_from_env_or("error")
    with open_client(zenoh_config_from_args(args)) as session:
        report = plug(session, sequence, args.robot, args.plug_timeout)
    print(f"plugged {sequence}: model {report['model_id']}", file=sys.stderr)
    return {"sequence": report["sequence"], "model_id": report["model_id"]}
