"""``moirs plug SEQ`` (or ``--from design.json``, ``--from -``): the simulated chain becomes SEQ.

For a running ``moirs up``: unplugs what differs from SEQ and plugs the rest (design/plug.py),
then waits until modelgen has the model of SEQ. The output of ``moirs design --json`` can be
fed to it, as a file or on stdin::

    moirs design --scene farm_cell --inventory H:3,L:3,links:3 --json > design.json
    moirs plug --from design.json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from common.fabric.exceptions import MoirsError

__all__ = ["add_arguments", "add_plug_timeout", "run"]


def add_plug_timeout(parser: argparse.ArgumentParser, help_prefix: str = "") -> None:
    """``--plug-timeout S`` (old name ``--wait``): how long the new model may take."""
    from common.fabric.cli_types import number

    parser.add_argument(
        "--plug-timeout",
        "--wait",
        dest="plug_timeout",
        type=number("plug timeout", "s", minimum=0, exclusive_minimum=True),
        default=60.0,
        metavar="S",
        help=f"{help_prefix}seconds to wait for the new model (default 60; --wait is its old name)",
    )


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from common.fabric.zenoh_conf import add_zenoh_arguments

    what = parser.add_mutually_exclusive_group(required=True)
    what.add_argument("sequence", nargs="?", help="e.g. 'H1-L3(pivot=90,port=45)-L1'")
    what.add_argument(
        "--from",
        dest="from_file",
        metavar="FILE",
        help='the best arm of `moirs design --json` output (or {"sequence": ...}); - for stdin',
    )
    add_plug_timeout(parser)
    parser.add_argument("--json", action="store_true", help="print the new model's info as JSON")
    add_zenoh_arguments(parser)


def _sequence_text(args: argparse.Namespace) -> str:
    from design.plug import sequence_from_document

    if args.sequence is not None:
        return str(args.sequence)
    where = "stdin" if args.from_file == "-" else args.from_file
    try:
        text = sys.stdin.read() if args.from_file == "-" else Path(args.from_file).read_text()
    except OSError as exc:
        raise MoirsError(f"--from {args.from_file}: {exc.strerror or exc}") from None
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as exc:
        raise MoirsError(f"{where}: not JSON ({exc})") from None
    return sequence_from_document(doc, where)


def plug(session: Any, sequence: str, robot: str, timeout_s: float) -> dict[str, Any]:
    """Reconfigure to ``sequence`` with progress lines on stderr; returns the report."""
    from common.model.sequence import format_sequence, parse_sequence
    from design.plug import plug_sequence

    target = parse_sequence(sequence)
    info = plug_sequence(
        session,
        target,
        robot,
        timeout_s,
        say=lambda text: print(f"moirs plug: {text}", file=sys.stderr, flush=True),
    )
    return {
        "sequence": info.get("sequence", format_sequence(target)),
        "model_id": info.get("model_id"),
        "dof": info.get("dof"),
        "unplugged_at": info.get("unplugged_at"),
        "plugged": info.get("plugged", []),
    }


def run(args: argparse.Namespace) -> int:
    import zenoh

    from common.fabric.session import open_client
    from common.fabric.zenoh_conf import zenoh_config_from_args

    text = _sequence_text(args)
    zenoh.init_log_from_env_or("error")
    with open_client(zenoh_config_from_args(args)) as session:
        report = plug(session, text, args.robot, args.plug_timeout)
    if args.json:
        print(json.dumps(report))
    else:
        print(f"plugged {report['sequence']}: model {report['model_id']} ({report['dof']} DoF)")
    return 0
