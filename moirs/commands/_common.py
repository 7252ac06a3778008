"""Helpers shared by the model commands: parse, check and warn, the same way everywhere."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence as Seq

from common.assembly import check_assembly, grid_warnings, rule_violations
from common.catalogue import Catalogue, default_catalogue, load_catalogue
from common.sequence import Sequence, parse_sequence

__all__ = ["add_model_arguments", "load_sequence"]


def add_model_arguments(parser: argparse.ArgumentParser) -> None:
    """``SEQUENCE``, ``--catalogue`` and ``--no-rules``: the same for every model command."""
    parser.add_argument("sequence", help="e.g. 'H1-L3(pivot=90,port=45)-L1'")
    parser.add_argument(
        "--catalogue",
        action="append",
        default=[],
        metavar="FILE",
        help="extra module catalogue data file (repeatable)",
    )
    parser.add_argument(
        "--no-rules",
        action="store_true",
        help="report assembly-rule violations as warnings (for sub-assemblies such as a wrist)",
    )


def load_sequence(
    text: str, extra_catalogues: Seq[str] = (), *, rules: bool = True
) -> tuple[Sequence, Catalogue]:
    """Parse and check a sequence; print warnings on stderr. Raises MoirsError."""
    catalogue = load_catalogue(extra_catalogues) if extra_catalogues else default_catalogue()
    sequence = parse_sequence(text, catalogue)
    if rules:
        warnings = [str(w) for w in check_assembly(sequence, catalogue)]
    else:
        warnings = [v.message for v in rule_violations(sequence, catalogue)]
        warnings += [str(w) for w in grid_warnings(sequence, catalogue)]
    for warning in warnings:
        print(f"warning: {warning}", file=sys.stderr)
    return sequence, catalogue
