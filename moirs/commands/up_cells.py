"""What ``moirs up`` starts: its cells, and each cell's child processes and command lines.

A cell is one simulated arm under one robot name (one robot, ``--fleet N`` or each
``--cell NAME=SEQUENCE``); its children are ``python -m moirs <command> --robot R --connect
<router>`` each, logged to ``<log-dir>/<command>.log``, the recorder first, with
``--config DIR/ROLE.json5`` under ``--secure DIR``. This is apart from
:mod:`moirs.commands.up`, which opens the router, supervises the children and tells the story,
because it starts nothing: it turns the parsed arguments into data, which the tests read
without a router.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from common.fabric.keys import DEFAULT_ROBOT
from moirs.commands.supervisor import Child

__all__ = [
    "DEFAULT_SEQUENCE",
    "ROLE_OF",
    "SERVICES",
    "SINGLE_ROBOT_ONLY",
    "Cell",
    "_children",
    "_recording_bytes",
    "cells",
]

#: paper section 5.2: the 3-DoF vertical-farm cell arm
DEFAULT_SEQUENCE = "H1-L3(pivot=90,port=45)-L1"
#: start order; a command that is not installed in COMMANDS is left out
SERVICES = ("sim", "discovery", "modelgen", "planner", "actuator-bus")
#: the certificate (role) of a child in --secure mode, where it is not the child's name
ROLE_OF = {"record": "recorder", "view": "viewer", "foxglove": "viewer", "ros2": "operator"}
#: bridges that bind one fixed port or topic set, so they serve one robot, not a fleet
SINGLE_ROBOT_ONLY = ("ros2", "foxglove")


@dataclass(frozen=True)
class Cell:
    """One simulated arm and its services, under its own robot name (a fleet has several).

    ``log_dir`` holds its services' logs (``LOG_DIR`` itself for a single robot,
    ``LOG_DIR/<robot>`` in a fleet); ``record`` is its MCAP file, or None without a recorder.
    """

    robot: str
    sequence: str
    log_dir: Path
    record: Path | None
    #: one of several: its children's labels and console lines name the robot
    in_fleet: bool = False


def cells(args: argparse.Namespace) -> list[Cell]:
    """The cells that ``args`` ask for: one robot, ``--fleet N`` or each ``--cell``.

    Raises ``ValueError`` naming a bad robot name, a bad sequence, a name given twice, or a
    flag that serves one robot only."""
    from common.fabric.keys import validate_robot
    from common.model.sequence import parse_sequence

    fleet = getattr(args, "fleet", None)
    given = getattr(args, "cell", None)
    robot = args.robot or os.environ.get("MOIRS_ROBOT") or DEFAULT_ROBOT
    sequence = args.sequence or DEFAULT_SEQUENCE
    if given:
        both = [f"--{f} {getattr(args, f)}" for f in ("robot", "sequence") if getattr(args, f)]
        if both:
            raise ValueError(
                f"{' and '.join(both)}: each --cell names its robot and its arm "
                "(NAME=SEQUENCE): expected no --robot or --sequence with --cell"
            )
        pairs = []
        for text in given:
            name, sep, sequence = text.partition("=")
            if not sep or not name.strip() or not sequence.strip():
                raise ValueError(f"--cell {text!r}: expected NAME=SEQUENCE, e.g. cell1=H1-L4")
            pairs.append((name.strip(), sequence.strip()))
    elif fleet is not None:
        pairs = [(f"{robot}{i}", sequence) for i in range(1, int(fleet) + 1)]
    else:
        pairs = [(robot, sequence)]
    names = [name for name, _ in pairs]
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:
        raise ValueError(f"--cell: robot name(s) {', '.join(twice)} given twice: expected one each")
    many = len(pairs) > 1 or bool(given) or fleet is not None
    if many:
        bridges = [f"--{b}" for b in SINGLE_ROBOT_ONLY if getattr(args, b, False)]
        if bridges:
            raise ValueError(
                f"{' '.join(bridges)} serve(s) one robot: expected no fleet with it; run "
                f"`moirs {bridges[0][2:]} --robot NAME` beside the fleet for the cell you want"
            )
        if args.record is not None:
            raise ValueError(
                f"--record {args.record}: a fleet records each cell in LOG_DIR/<robot>/: "
                "expected no --record with --fleet or --cell"
            )
    out = []
    for name, sequence in pairs:
        validate_robot(name)
        try:
            parse_sequence(sequence)
        except ValueError as exc:
            if not many:
                raise
            raise ValueError(f"robot {name}: {exc}") from None
        log_dir = args.log_dir / name if many else args.log_dir
        record = None
        if not args.no_record:
            record = (
                Path(args.record)
                if args.record is not None
                else log_dir / time.strftime("moirs-%Y%m%d-%H%M%S.mcap")
            )
        out.append(Cell(name, sequence, log_dir, record, in_fleet=many))
    return out


def _children(
    args: argparse.Namespace, endpoint: str, installed: set[str], cell: Cell | None = None
) -> list[Child]:
    """The processes of one cell (default: the one robot of ``args``), recorder first."""
    if cell is None:
        cell = cells(args)[0]
    wanted = [s for s in SERVICES if s in installed]
    if args.only:
        only = [s.strip() for s in args.only.split(",") if s.strip()]
        unknown = [s for s in only if s not in wanted]
        if unknown:
            raise SystemExit(
                f"moirs up: error: --only {','.join(unknown)}: expected some of {','.join(wanted)}"
            )
        wanted = [s for s in wanted if s in only]
    base = [sys.executable, "-m", "moirs"]
    common = ["--robot", cell.robot, "--connect", endpoint]
    tag = cell.robot if cell.in_fleet else ""
    children = []

    def child(name: str, extra: list[str] | None = None) -> Child:
        argv = [*base, name, *common, *(extra or [])]
        return Child(name, argv, cell.log_dir / f"{name}.log", robot=tag)

    for name in wanted:
        children.append(child(name, ["--sequence", cell.sequence] if name == "sim" else None))
    if args.view and "view" in installed:
        children.append(child("view"))
    for extra_service in SINGLE_ROBOT_ONLY:  # issue 15: opt-in bridges
        if getattr(args, extra_service) and extra_service in installed:
            children.append(child(extra_service))
    if cell.record is not None and "record" in installed:
        record = cell.record
        recorder = child("record", ["-o", str(record)])
        # a recorder whose file still grows is finishing it: never cut it off
        recorder.progress = lambda: _recording_bytes(record)
        children.insert(0, recorder)
    if args.secure is not None:
        from common.fabric.certs import CertDir

        for c in children:
            role = ROLE_OF.get(c.name, c.name)
            c.argv += ["--config", str(CertDir(args.secure).client_config(role))]
    return children


def _recording_bytes(record: Path) -> int:
    from services.recorder.files import run_files

    total = 0
    for path in run_files(record):
        with contextlib.suppress(OSError):
            total += path.stat().st_size
    return total
