"""``moirs export --ros2 REC.mcap OUT/``: a recording as a rosbag2 (MCAP storage, CDR)."""

from __future__ import annotations

import argparse

from common.fabric.keys import DEFAULT_ROBOT, validate_robot

__all__ = ["add_arguments", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--ros2",
        action="store_true",
        required=True,
        help="write a rosbag2 directory (MCAP storage, CDR) of the ROS 2 bridge's topics",
    )
    parser.add_argument("recording", metavar="REC.mcap", help="a moirs recording")
    parser.add_argument(
        "output", metavar="OUT", help="the rosbag2 directory to create (must not exist)"
    )
    parser.add_argument(
        "--robot",
        type=validate_robot,
        default=DEFAULT_ROBOT,
        help=f"whose keys to export, for a recording of several robots (default: {DEFAULT_ROBOT})",
    )


def run(args: argparse.Namespace) -> int:
    from services.ros2_bridge.export import export_rosbag2

    stats = export_rosbag2(args.recording, args.output, args.robot)
    topics = ", ".join(f"{topic} {n}" for topic, n in sorted(stats.messages.items()))
    skipped = f"; skipped {stats.skipped} undecodable samples" if stats.skipped else ""
    print(f"wrote {stats.total} messages to {args.output}: {topics or 'none'}{skipped}")
    return 0
