"""``moirs render SEQUENCE -o FILE.png``: a picture of a sequence, with no display and no GPU.

An arm that breaks an assembly rule is still drawn, with a warning: a picture is how one
shows a sub-assembly such as the paper's L1-L4-L1 wrist, or a bad chain in an issue report.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

from common.fabric.cli_types import add_degrees_flag, add_joint_values, number
from moirs.commands._common import add_catalogue_argument, load_sequence

__all__ = ["add_arguments", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from viewer.render import DEFAULT_AZIMUTH_DEG, DEFAULT_ELEVATION_DEG

    parser.add_argument("sequence", help="e.g. 'H1-L3(pivot=90,port=45)-L1'")
    parser.add_argument("-o", "--output", type=Path, required=True, help="PNG file to write")
    parser.add_argument("--width", type=int, default=800, help="pixels (default: 800)")
    parser.add_argument("--height", type=int, default=600, help="pixels (default: 600)")
    add_joint_values(
        parser, "--q", "--joints", dest="joints", help="joint angles, one per joint (default: 0)"
    )
    add_degrees_flag(parser, "--q")
    parser.add_argument(
        "--azimuth",
        type=number("azimuth", "deg"),
        default=DEFAULT_AZIMUTH_DEG,
        help=f"camera azimuth about z from +x, deg (default: {DEFAULT_AZIMUTH_DEG})",
    )
    parser.add_argument(
        "--elevation",
        type=number("elevation", "deg"),
        default=DEFAULT_ELEVATION_DEG,
        help=f"camera elevation, deg (default: {DEFAULT_ELEVATION_DEG})",
    )
    add_catalogue_argument(parser)


def run(args: argparse.Namespace) -> int:
    from viewer.raster import write_png
    from viewer.render import render_sequence

    # A rule-breaking arm is still drawn: its violations are only warnings here.
    sequence, catalogue = load_sequence(args.sequence, args.catalogue, rules=False)
    q = args.joints
    if q is not None and args.deg:
        q = [math.radians(x) for x in q]
    image = render_sequence(
        sequence, q, args.width, args.height, args.azimuth, args.elevation, catalogue=catalogue
    )
    write_png(args.output, image)
    print(f"wrote {args.output} ({args.width} x {args.height})", file=sys.stderr)
    return 0
