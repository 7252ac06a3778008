"""``moirs design --scene FILE --inventory H:3,L:3,links:3``: the arm to build for a task.

Searches the assemblies the inventory and the assembly rules allow for the ones that reach
every target of the scene collision-free, within the actuators' torques at the payload, and
ranks them by a lexicographic cost: modules, then mass, then the timed tour of the targets
(``--objective`` reorders it). See docs/design.md. Exit status 0 when some arm is feasible,
1 when none is (the report then names the best arm and each missed target).
"""

from __future__ import annotations

import argparse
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
    parser.add_argument(
        "--wait",
        type=float,
        default=60.0,
        metavar="S",
        help="with --plug: seconds to wait for the new model (default 60)",
    )
    add_zenoh_arguments(parser)


def _progress(enabled: bool):  # type: ignore[no-untyped-def]
    if not enabled:
        return None, lambda: None
    from tqdm import tqdm

    bar = tqdm(total=1, file=sys.stderr, leave=False, dynamic_ncols=True)

    def update(label: str, done: int, total: int) -> None:
        bar.set_description_str(label, refresh=False)
        bar.total = total
        bar.n = done
        bar.refresh()

    return update, bar.close


def run(args: argparse.Namespace) -> int:
    from common.fabric.exceptions import MoirsError
    from common.model.scene import farm_cell_scene, load_scene
    from design.evaluate import Task
    from design.inventory import parse_inventory, twist_choices
    from design.report import report_dict, report_text
    from design.search import SearchOptions, parse_objective, search
    from design.task import base_pose, scene_in_base, task_targets
    from moirs.commands._common import write_report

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
    update, close = _progress(sys.stderr.isatty() and not args.json)
    options = SearchOptions(
        top=args.top,
        seed=args.seed,
        workers=args.workers,
        objective=parse_objective(args.objective),
        exhaustive_limit=args.exhaustive_limit,
        budget=args.budget,
        choices=choices,
        method=args.method,
        progress=update,
    )
    try:
        result = search(task, inventory, options)
    finally:
        close()
    doc = report_dict(result, task, str(inventory), args.scene)
    if args.base is not None:  # what `moirs plan --scene` needs for this arm
        doc["base"] = args.base
        doc["scene_in_base"] = scene.to_dict()
    if result.feasible and args.render is not None:
        _render(args.render, doc["ranked"][0], scene)
    if result.feasible and args.plug:
        doc["plugged"] = _plug(args, doc["ranked"][0]["sequence"])
    write_report(doc, args.json, report_text)
    return 0 if result.feasible else 1


def _render(path: Path, arm: dict[str, Any], scene: Any) -> None:
    from common.model.sequence import parse_sequence
    from design.picture import render_design
    from viewer.raster import write_png

    poses = [t["q_rad"] for t in arm["targets"] if t.get("q_rad") is not None]
    targets = [p.tolist() for p in scene_targets_of(scene).values()]
    write_png(path, render_design(parse_sequence(str(arm["sequence"])), scene, poses, targets))
    print(f"wrote {path}", file=sys.stderr)


def scene_targets_of(scene: Any) -> dict[str, Any]:
    from common.model.scene import scene_targets

    return scene_targets(scene)


def _plug(args: argparse.Namespace, sequence: str) -> dict[str, object]:
    import zenoh

    from common.fabric.zenoh_conf import zenoh_config_from_args
    from common.model.sequence import parse_sequence
    from design.plug import plug_sequence

    zenoh.init_log_from_env_or("error")
    with zenoh.open(zenoh_config_from_args(args)) as session:
        info = plug_sequence(session, parse_sequence(sequence), args.robot, args.wait)
    print(f"plugged {sequence}: model {info.get('model_id')}", file=sys.stderr)
    return {"sequence": info.get("sequence"), "model_id": info.get("model_id")}
