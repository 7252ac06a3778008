"""``moirs up``: the whole system on one machine.

An embedded Zenoh router, the simulated chain, every service as its own process under a
supervisor that restarts a crashed one, and the MCAP recorder. Ctrl-C (or SIGTERM) stops
the children in reverse start order, the recorder last so that the file holds everything,
and leaves a valid MCAP and no orphans. A recorder still finishing its file (its size keeps
growing) is waited for however long its backlog takes, and the time is printed; a second
Ctrl-C cuts it off.

The console tells the story (:mod:`moirs.commands.up_story`): each chain change as discovery
words it, each service fault, and ``model ready`` once every service started here is ready on
the chain's model, as their status keys say (docs/architecture.md, "Ready").

Each child is ``python -m moirs <command> --robot R --connect <router>``; its output goes
to ``<log-dir>/<command>.log``. With ``--secure DIR`` (docs/security.md) the router speaks
mTLS only, with the generated ACL, and each child gets ``--config DIR/ROLE.json5``. A
restarted recorder continues in ``NAME.1.mcap`` and so on; every file is printed at the end.
Which cells and children, with which command lines, is :mod:`moirs.commands.up_cells`.
"""

from __future__ import annotations

import argparse
import contextlib
import signal
import sys
import threading
import time
from pathlib import Path
from types import FrameType
from typing import TYPE_CHECKING

from common.fabric.cli_types import number
from moirs.commands.supervisor import Child, Supervisor
from moirs.commands.up_cells import DEFAULT_SEQUENCE as DEFAULT_SEQUENCE
from moirs.commands.up_cells import ROLE_OF as ROLE_OF
from moirs.commands.up_cells import SERVICES as SERVICES
from moirs.commands.up_cells import SINGLE_ROBOT_ONLY as SINGLE_ROBOT_ONLY
from moirs.commands.up_cells import Cell, _children, _recording_bytes, cells

if TYPE_CHECKING:
    import zenoh

    from common.fabric.readiness import StatusBoard
    from moirs.commands.up_story import UpConsole

__all__ = ["DEFAULT_SEQUENCE", "Cell", "Child", "Supervisor", "add_arguments", "cells", "run"]

DEFAULT_LISTEN = "tcp/127.0.0.1:7447"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    # None: not given (resolved in cells()), so that --cell can refuse them rather than
    # ignore them
    parser.add_argument(
        "--sequence", help=f"the simulated arm (default: {DEFAULT_SEQUENCE}; not with --cell)"
    )
    parser.add_argument(
        "--robot",
        help="robot name, the {robot} of every key (default: $MOIRS_ROBOT or arm; with "
        "--fleet, the prefix of the cells' names; not with --cell)",
    )
    parser.add_argument(
        "--listen",
        default=DEFAULT_LISTEN,
        metavar="ENDPOINT",
        help=f"where the embedded router listens (default {DEFAULT_LISTEN})",
    )
    parser.add_argument(
        "--log-dir",
        type=Path,
        default=Path("logs"),
        help="service logs and the MCAP (default: ./logs)",
    )
    parser.add_argument(
        "--record", metavar="FILE", help="MCAP file (default: LOG_DIR/moirs-<time>.mcap)"
    )
    parser.add_argument("--no-record", action="store_true", help="do not run the recorder")
    parser.add_argument(
        "--secure",
        type=Path,
        metavar="DIR",
        help="mTLS only, with the generated ACL: the router and every service use the "
        "certificates `moirs certs DIR` made (docs/security.md)",
    )
    parser.add_argument(
        "--spares",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="keep a warm spare of each service, so that a crashed one is replaced in a "
        "fraction of a second (default: on for one cell, off for a fleet, where the spares' "
        "memory, about 450 MB a cell, counts)",
    )
    parser.add_argument("--view", action="store_true", help="also serve the 3-D view")
    parser.add_argument(
        "--ros2", action="store_true", help="also serve the ROS 2 topics (moirs ros2, domain 0)"
    )
    parser.add_argument(
        "--foxglove",
        action="store_true",
        help="also serve Foxglove's WebSocket (moirs foxglove, 127.0.0.1:8765)",
    )
    parser.add_argument(
        "--only",
        metavar="NAMES",
        help="comma-separated subset of services to run (default: all installed)",
    )
    parser.add_argument(
        "--duration",
        type=number("duration", "s", minimum=0, exclusive_minimum=True),
        metavar="S",
        help="stop by itself after S seconds (for scripts)",
    )
    fleet = parser.add_mutually_exclusive_group()
    fleet.add_argument(
        "--fleet",
        type=number("fleet size", minimum=1, maximum=64, integer=True),
        metavar="N",
        help="N simulated cells on this one router, robots ROBOT1 ... ROBOTN, each with its "
        "own simulator and services, all of --sequence (logs in LOG_DIR/ROBOTi/)",
    )
    fleet.add_argument(
        "--cell",
        action="append",
        metavar="NAME=SEQUENCE",
        help="one simulated cell of a fleet: its robot name and arm; repeatable (instead of "
        "--robot and --sequence)",
    )


def _print_recordings(record: Path, robot: str = "") -> None:
    """Every file of this run's recording; a restarted recorder wrote NAME.1.mcap and so on."""
    from services.recorder.files import is_complete, run_files

    files = run_files(record)
    print(f"moirs up: {robot + ' ' if robot else ''}recorded {len(files)} file(s):", flush=True)
    for path in files:
        state = (
            "complete"
            if is_complete(path)
            else f"cut off by a crash: `moirs record --recover {path} OUT.mcap` indexes it"
        )
        print(f"  {path} ({state})", flush=True)


def _stop_all(supervisor: Supervisor, records: dict[str, Path]) -> None:
    """Stop every child, saying how long each recorder takes to finish its file.

    ``records``: each recorder's file by its child's :attr:`~Child.robot`."""

    def on_wait(child: Child, elapsed_s: float) -> None:
        what = f"{child.label} to stop"
        record = records.get(child.robot)
        if child.name == "record" and record is not None:
            size_mb = _recording_bytes(record) / 1e6
            what = f"the recorder{_of(child)} to finish its file ({size_mb:.1f} MB so far)"
        print(
            f"moirs up: waiting {elapsed_s:.0f} s for {what}; Ctrl-C again cuts it off",
            flush=True,
        )

    took = supervisor.stop(on_wait)
    for child in supervisor.children:
        if child.name != "record" or child.label not in took:
            continue
        how = "was killed after" if child.killed else "finished its file in"
        print(f"moirs up: the recorder{_of(child)} {how} {took[child.label]:.1f} s", flush=True)


def _of(child: Child) -> str:
    return f" of {child.robot}" if child.robot else ""


def _story(
    stack: contextlib.ExitStack, router: zenoh.Session, cell: Cell, children: list[Child]
) -> tuple[UpConsole, StatusBoard]:
    """One cell's console and the status board it reads; its own status (service ``up``:
    ready once every child is) and, with a recorder, the recent messages that a restarted
    recorder catches up from. All of them close with ``stack``."""
    from common.fabric.lifecycle import StatusReporter
    from common.fabric.readiness import Change, StatusBoard
    from common.fabric.service import Service
    from moirs.commands.up_story import STATUS_NAME, UpConsole
    from services.recorder.cache import RecentCache

    def emit(line: str) -> None:
        print(f"[{cell.robot}] {line}" if cell.in_fleet else line, flush=True)

    console = UpConsole((c.name for c in children), emit=emit)
    if cell.record is not None:
        stack.enter_context(RecentCache(router, cell.robot))
    own = stack.enter_context(Service(router, cell.robot, "up", handle_signals=False))
    by_status = {STATUS_NAME.get(c.name, c.name): c for c in children}

    def on_change(change: Change) -> None:
        # the supervisor tells a killed service from a crash loop by this (Child.ready_s)
        if change.what == "status" and getattr(change.value, "state", None) == "ready":
            child = by_status.get(change.service)
            if child is not None:
                child.ready_s = time.monotonic()
        console.on_change(change)

    board = stack.enter_context(StatusBoard(router, cell.robot, on_change=on_change))
    console.reporter = StatusReporter(own)
    return console, board


def _print_banner(
    args: argparse.Namespace, endpoint: str, fleet: list[Cell], by_cell: dict[str, list[Child]]
) -> None:
    from services.recorder.files import part_path

    def say(line: str) -> None:
        print(line, flush=True)

    first = fleet[0]
    if first.in_fleet:
        say(f"moirs up: Zenoh router on {endpoint} (a fleet of {len(fleet)} cells)")
    else:
        say(f"moirs up: Zenoh router on {endpoint} (robot {first.robot!r})")
    if args.secure is not None:
        say(f"  secure: mTLS only, ACL on; certificates in {args.secure}")
    for cell in fleet:
        who = f"  {cell.robot}: " if cell.in_fleet else "  "
        say(f"{who}simulated arm: {cell.sequence}")
        say(f"{who}logs: {cell.log_dir}/<service>.log")
        if cell.record is not None:
            after = part_path(cell.record, 1).name
            say(f"{who}recording: {cell.record} (after a recorder restart: {after}, ...)")
    names = [c.name for c in by_cell[first.robot]]
    say(f"  services{' of each cell' if first.in_fleet else ''}: {', '.join(names)}")
    if args.view:
        say(
            f"  view: http://127.0.0.1:8080/ (if taken, the next free port: see "
            f"{first.log_dir}/view.log{' and the other cells' if first.in_fleet else ''})"
        )
    say("  Ctrl-C stops everything")


def run(args: argparse.Namespace) -> int:
    import zenoh

    from common.fabric.zenoh_conf import make_config
    from moirs.cli import COMMANDS

    try:
        # a bad sequence, robot name or flag fails here, with its message, exit 2
        fleet = cells(args)
    except ValueError as exc:
        print(f"moirs up: error: {exc}", file=sys.stderr)
        return 2
    for cell in fleet:
        cell.log_dir.mkdir(parents=True, exist_ok=True)
    endpoint = args.listen
    router_conf = make_config(mode="router", listen=[endpoint], connect=[])
    if args.secure is not None:
        from common.fabric.acl import acl_config
        from common.fabric.certs import CertDir, router_settings, tls_endpoint
        from common.fabric.zenoh_conf import apply_settings

        endpoint = tls_endpoint(endpoint)
        certs = CertDir(args.secure).check()
        router_conf = make_config(mode="router", listen=[endpoint], connect=[])
        apply_settings(router_conf, router_settings(certs, acl_config()))
    zenoh.init_log_from_env_or("error")
    try:
        router = zenoh.open(router_conf)
    except zenoh.ZError as exc:
        print(f"moirs up: error: cannot listen on {endpoint}: {exc}", file=sys.stderr)
        return 2
    installed = set(COMMANDS)
    by_cell = {cell.robot: _children(args, endpoint, installed, cell) for cell in fleet}
    supervisor = Supervisor(
        [child for children in by_cell.values() for child in children],
        spares=args.spares if args.spares is not None else not fleet[0].in_fleet,
    )
    stop = threading.Event()
    interrupted = threading.Event()  # a Ctrl-C, not a SIGTERM: exit 130, as every command

    def on_signal(signum: int, _frame: FrameType | None) -> None:
        if supervisor.stopping.is_set():
            supervisor.force.set()  # a second Ctrl-C: do not wait for anyone
        if signum == signal.SIGINT:
            interrupted.set()
        stop.set()

    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, on_signal)

    with router, contextlib.ExitStack() as stack:
        stories = [_story(stack, router, cell, by_cell[cell.robot]) for cell in fleet]
        consoles = [console for console, _ in stories]
        _print_banner(args, endpoint, fleet, by_cell)
        supervisor.start()
        for console, board in stories:
            console.attach(board)
        deadline = None if args.duration is None else time.monotonic() + args.duration
        try:
            while not stop.wait(0.2):
                for note in supervisor.poll():
                    print(f"moirs up: {note}", flush=True)
                for console in consoles:
                    console.tick()
                if deadline is not None and time.monotonic() >= deadline:
                    break
        finally:
            lags = []
            for cell, console in zip(fleet, consoles, strict=True):
                console.stopping = True
                lag = console.recorder_lag()
                if lag:
                    lags.append(f"{cell.robot}: {lag}" if cell.in_fleet else lag)
            said = f" (recorder: {'; '.join(lags)})" if lags else ""
            print(f"moirs up: stopping{said}", flush=True)
            records = {(c.robot if c.in_fleet else ""): c.record for c in fleet if c.record}
            _stop_all(supervisor, records)
    for cell in fleet:
        if cell.record is not None:
            _print_recordings(cell.record, cell.robot if cell.in_fleet else "")
    print("moirs up: stopped", flush=True)
    if interrupted.is_set():
        # after the story of the stop: a Ctrl-C ends as it does for every command (cli.md)
        print("interrupted", file=sys.stderr, flush=True)
        from moirs.exits import ExitCode

        return ExitCode.INTERRUPTED
    return 0
