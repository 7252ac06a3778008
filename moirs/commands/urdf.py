"""``moirs urdf SEQUENCE [-o FILE] [--name NAME]``: the URDF of a sequence."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from moirs.commands._common import add_model_arguments, load_sequence

__all__ = ["add_arguments", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_model_arguments(parser)
    parser.add_argument("-o", "--output", type=Path, help="write here instead of stdout")
    parser.add_argument("--name", default="arm", help="robot name suffix: mod<n>_NAME")


def run(args: argparse.Namespace) -> int:
    from common.model.urdf import sequence_to_urdf

    sequence, catalogue = load_sequence(args.sequence, args.catalogue, rules=not args.no_rules)
    try:
        text = sequence_to_urdf(sequence, name=args.name, catalogue=catalogue)
    except ValueError as exc:
        print(f"moirs urdf: error: {exc}", file=sys.stderr)
        return 2
    if args.output is None:
        sys.stdout.write(text)
    else:
        args.output.write_text(text)
        print(f"wrote {args.output} ({sequence.dof} joints)", file=sys.stderr)
    return 0
