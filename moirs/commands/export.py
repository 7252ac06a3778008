"""``moirs export``: a recording as a rosbag2, or the arm as a MoveIt 2 config package.

- ``moirs export --ros2 REC.mcap OUT/``: a rosbag2 (MCAP storage, CDR) of the bridge's topics;
- ``moirs export --moveit DIR [--sequence SEQ]``: a MoveIt 2 config package (Setup
  Assistant's Jazzy layout) for the running system's model, or for ``SEQ``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

__all__ = ["add_arguments", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from common.fabric.zenoh_conf import add_zenoh_arguments

    what = parser.add_mutually_exclusive_group(required=True)
    what.add_argument(
        "--ros2",
        action="store_true",
        help="write a rosbag2 directory (MCAP storage, CDR) of the ROS 2 bridge's topics",
    )
    what.add_argument(
        "--moveit",
        type=Path,
        metavar="DIR",
        help="write a MoveIt 2 config package (MoveIt Setup Assistant's Jazzy layout) into "
        "DIR, on the bridge's FollowJointTrajectory action",
    )
    parser.add_argument(
        "recording", metavar="REC.mcap", nargs="?", help="a moirs recording (--ros2)"
    )
    parser.add_argument(
        "output", metavar="OUT", nargs="?", help="the rosbag2 directory to create (must not exist)"
    )
    parser.add_argument(
        "--sequence",
        metavar="SEQ",
        help="--moveit: the package of this sequence, e.g. 'H1-L3(pivot=90,port=45)-L1' "
        "(default: the model of the running system, asked of modelgen)",
    )
    add_zenoh_arguments(parser)  # --robot: whose keys (a recording of several robots, --moveit)


def _ros2(args: argparse.Namespace) -> int:
    from services.ros2_bridge.export import ExportStats, export_rosbag2

    if args.recording is None or args.output is None or args.sequence is not None:
        print(
            "moirs export: error: --ros2 takes REC.mcap and OUT (and no --sequence), "
            f"got {args.recording!r} and {args.output!r}",
            file=sys.stderr,
        )
        return 2
    from moirs.progress import Progress

    size_mb = Path(args.recording).stat().st_size / 1e6 if Path(args.recording).is_file() else None
    # a long recording takes a minute: say what is going on (issue 24)
    with Progress("moirs export", "MB", size_mb) as bar:
        bar.line(f"{args.recording} -> {args.output}")

        def progress(read: int, stats: ExportStats) -> None:
            bar.update(round(read / 1e6, 1), f"{stats.total} messages written")

        try:
            stats = export_rosbag2(args.recording, args.output, args.robot, on_progress=progress)
        except KeyboardInterrupt:
            bar.close()
            print(f"moirs export: removed the unfinished {args.output}", file=sys.stderr)
            raise
    topics = ", ".join(f"{topic} {n}" for topic, n in sorted(stats.messages.items()))
    skipped = f"; skipped {stats.skipped} undecodable samples" if stats.skipped else ""
    print(f"wrote {stats.total} messages to {args.output}: {topics or 'none'}{skipped}")
    return 0


def _moveit(args: argparse.Namespace) -> int:
    from services.ros2_bridge import moveit

    if args.recording is not None:
        print(
            f"moirs export: error: --moveit DIR takes no recording, got {args.recording!r}",
            file=sys.stderr,
        )
        return 2
    if args.sequence is not None:
        model = moveit.model_of_sequence(args.sequence, args.robot)
    else:
        from common.fabric.session import open_client
        from common.fabric.zenoh_conf import zenoh_config_from_args

        with open_client(zenoh_config_from_args(args)) as session:
            model = moveit.model_of_system(session, args.robot)
    try:
        written = moveit.write_package(model, args.moveit)
    except (FileExistsError, ValueError) as exc:
        print(f"moirs export: error: {exc}", file=sys.stderr)
        return 2
    print(
        f"wrote {moveit.package_name(model.robot_name)} ({len(written)} files, joints "
        f"{', '.join(model.joint_names)}) to {args.moveit}; controller "
        f"{moveit.CONTROLLER}/follow_joint_trajectory"
    )
    return 0


def run(args: argparse.Namespace) -> int:
    return _moveit(args) if args.moveit is not None else _ros2(args)
