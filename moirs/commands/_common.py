"""Helpers shared by the model commands: parse, check and warn, the same way everywhere."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable
from collections.abc import Sequence as Seq
from typing import Any

from common.model.assembly import check_assembly, grid_warnings, rule_violations
from common.model.catalogue import Catalogue, default_catalogue, load_catalogue
from common.model.sequence import Sequence, parse_sequence

__all__ = [
    "add_catalogue_argument",
    "add_model_arguments",
    "catalogue_of",
    "load_sequence",
    "warning_lines",
    "write_report",
]


def add_catalogue_argument(
    parser: argparse.ArgumentParser, help: str = "extra module catalogue data file (repeatable)"
) -> None:
    """``--catalogue FILE`` (repeatable), read by :func:`catalogue_of`."""
    parser.add_argument("--catalogue", action="append", default=[], metavar="FILE", help=help)


def catalogue_of(extra_catalogues: Seq[str] = ()) -> Catalogue:
    """The default catalogue, or the base one merged with the ``--catalogue`` files given."""
    return load_catalogue(extra_catalogues) if extra_catalogues else default_catalogue()


def warning_lines(warnings: Seq[str]) -> list[str]:
    """The ``warnings:`` tail of a text report; nothing when there are none."""
    return ["", "warnings:", *(f"  - {w}" for w in warnings)] if warnings else []


def write_report(doc: dict[str, Any], as_json: bool, text: Callable[[dict[str, Any]], str]) -> None:
    """``doc`` on stdout: as strict JSON (no NaN) for ``--json``, else as ``text(doc)``."""
    if as_json:
        json.dump(doc, sys.stdout, indent=2, allow_nan=False)
        sys.stdout.write("\n")
    else:
        sys.stdout.write(text(doc))


def add_model_arguments(parser: argparse.ArgumentParser) -> None:
    """``SEQUENCE``, ``--catalogue`` and ``--no-rules``: the same for every model command."""
    parser.add_argument("sequence", help="e.g. 'H1-L3(pivot=90,port=45)-L1'")
    add_catalogue_argument(parser)
    parser.add_argument(
        "--no-rules",
        action="store_true",
        help="report assembly-rule violations as warnings (for sub-assemblies such as a wrist)",
    )


def load_sequence(
    text: str, extra_catalogues: Seq[str] = (), *, rules: bool = True
) -> tuple[Sequence, Catalogue]:
    """Parse and check a sequence; print warnings on stderr. Raises MoirsError."""
    catalogue = catalogue_of(extra_catalogues)
    sequence = parse_sequence(text, catalogue)
    if rules:
        warnings = [str(w) for w in check_assembly(sequence, catalogue)]
    else:
        warnings = [v.message for v in rule_violations(sequence, catalogue)]
        warnings += [str(w) for w in grid_warnings(sequence, catalogue)]
    for warning in warnings:
        print(f"warning: {warning}", file=sys.stderr)
    return sequence, catalogue
