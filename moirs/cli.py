"""The ``moirs`` console script.

Every sub-command is a module that exposes two functions::

    def add_arguments(parser: argparse.ArgumentParser) -> None: ...
    def run(args: argparse.Namespace) -> int: ...

Modules are imported lazily, only for the command that runs (or whose ``--help`` is asked
for): ``moirs --help``, a bare ``moirs`` and a mistyped command read only :data:`COMMANDS`, so
they answer at once rather than after importing Zenoh, OMPL and pinocchio.
A bad argument exits with status 2 and a one-line error on stderr, as argparse does; a
:class:`common.fabric.exceptions.MoirsError` raised by ``run`` prints one line too, and exits
with its class's code (:mod:`moirs.exits`); with ``--json`` the error is also JSON on stdout.
Ctrl-C prints ``interrupted`` and exits 130.
"""

from __future__ import annotations

import argparse
import difflib
import importlib
import json
import re
import signal
import socket
import sys
import threading
from collections.abc import Callable, Sequence
from typing import Any

from moirs.exits import EXIT_TABLE, ExitCode, error_document, exit_code_of
from moirs.standby import is_spare, wait_for_turn

__all__ = ["COMMANDS", "build_parser", "main", "version"]

#: command name -> (module path, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    # the whole system
    "up": ("moirs.commands.up", "the whole system on the simulated arm, with a Zenoh router"),
    "certs": ("moirs.commands.certs", "a CA and one mTLS certificate per role, for --secure"),
    # tools on a sequence, no services needed
    "urdf": ("moirs.commands.urdf", "URDF of a sequence"),
    "info": ("moirs.commands.info", "kinematics and dynamics summary of a sequence"),
    "dh2seq": ("moirs.commands.dh2seq", "a DH table to a sequence, with its fidelity"),
    "render": ("moirs.commands.render", "PNG picture of a sequence, with no display or GPU"),
    "view": ("moirs.commands.view", "the arm in the browser: live, or a static --sequence"),
    "design": ("moirs.commands.design", "the arm to build for a scene's targets from an inventory"),
    # clients of a running system
    "plan": ("moirs.commands.plan", "plan (and optionally execute) a motion via the planner"),
    "plug": ("moirs.commands.plug", "reconfigure the simulated chain to a given arm"),
    "status": ("moirs.commands.status", "each service's state on the current model"),
    "replay": ("moirs.commands.replay", "republish an MCAP recording into Zenoh"),
    "export": (
        "moirs.commands.export",
        "a recording as a rosbag2, or the arm as a MoveIt 2 config package",
    ),
    # one service or tool each, as moirs up and docker-compose run them
    "sim": ("simulator.cli", "simulate a chain of joint modules on a CAN bus"),
    "discovery": ("services.discovery.cli", "enumerate the CAN chain and publish its sequence"),
    "modelgen": ("services.modelgen.cli", "run the model-generation service"),
    "planner": ("services.planner.cli", "run the motion-planning service"),
    "actuator-bus": ("services.actuator_bus.cli", "stream trajectories to the CiA 402 drives"),
    "record": ("services.recorder.cli", "record moirs/ROBOT/** to an MCAP file"),
    "ros2": ("services.ros2_bridge.cli", "the arm as ROS 2 topics (rmw_zenoh) on the same router"),
    "foxglove": ("services.foxglove.cli", "the live system over Foxglove's WebSocket protocol"),
}

#: services that a person runs in a terminal: their own SIGINT handler stops them cleanly
#: (exit 0 under ``moirs up``), but a Ctrl-C at the terminal is still "interrupted", 130
_INTERACTIVE_SERVICES = frozenset({"view"})

#: set by :func:`main` when the command line asks for --json: usage errors become JSON too
_json_errors = False


def version() -> str:
    """The installed package's version (its metadata), else the source tree's."""
    from importlib import metadata

    try:
        return metadata.version("moirs")
    except metadata.PackageNotFoundError:
        from moirs import __version__

        return __version__


def _exit_epilog() -> str:
    rows = "\n".join(f"  {code:>3}  {text}" for code, text in EXIT_TABLE)
    return f"exit codes (the same for every command):\n{rows}"


class _VersionAction(argparse.Action):
    """``--version``, reading the package metadata only when asked (it costs ~0.1 s)."""

    def __init__(self, option_strings: Sequence[str], dest: str, **kwargs: object) -> None:
        super().__init__(option_strings, dest, nargs=0, help="print moirs' version and exit")

    def __call__(self, parser: argparse.ArgumentParser, *_args: object) -> None:
        print(f"moirs {version()}")
        parser.exit()


class _Parser(argparse.ArgumentParser):
    #: argparse's negative numbers, and comma lists that start with one (``--joints -30,45``)
    _NEGATIVE = re.compile(r"^-\d+$|^-\d*\.\d+$|^-(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?(,[-+.\deE]*)+$")

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._negative_number_matcher = self._NEGATIVE

    def error(self, message: str) -> None:  # type: ignore[override]
        # One line, status 2, as design.md §5 asks for every command.
        if _json_errors:
            print(json.dumps(error_document(message)))
        self.exit(ExitCode.USAGE, f"{self.prog}: error: {message}\n")


def _command_from_argv(argv: Sequence[str]) -> str | None:
    for token in argv:
        if not token.startswith("-"):
            return token
    return None


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The parser; only ``only``'s module is imported (none at all for ``None``)."""
    parser = _Parser(
        prog="moirs",
        description="moirs: plug-and-play software for modular, reconfigurable robot arms.",
        epilog=_exit_epilog(),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--version", action=_VersionAction)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True
    for name, (module_path, help_text) in COMMANDS.items():
        cmd_parser = sub.add_parser(name, help=help_text, description=help_text)
        if name == only:
            module = importlib.import_module(module_path)
            module.add_arguments(cmd_parser)
            # prepare(args): what a warm spare can do before its turn (moirs.standby)
            cmd_parser.set_defaults(_run=module.run, _prepare=getattr(module, "prepare", None))
    return parser


def _unknown_command(name: str) -> int:
    close = difflib.get_close_matches(name, list(COMMANDS), n=3, cutoff=0.5)
    hint = f"; did you mean {' or '.join(repr(c) for c in close)}?" if close else ""
    message = f"unknown command {name!r}{hint} (`moirs --help` lists them)"
    if _json_errors:
        print(json.dumps(error_document(message)))
    print(f"moirs: error: {message}", file=sys.stderr)
    return ExitCode.USAGE


def _interrupted() -> int:
    print("interrupted", file=sys.stderr)
    return ExitCode.INTERRUPTED


def main(argv: Sequence[str] | None = None) -> int:
    global _json_errors

    argv = list(sys.argv[1:] if argv is None else argv)
    _json_errors = "--json" in argv
    name = _command_from_argv(argv)
    try:
        if name is not None and name not in COMMANDS:
            return _unknown_command(name)
        parser = build_parser(only=name)
        if not argv:  # a bare `moirs`: what there is, not an error line alone
            parser.print_help(sys.stderr)
            return ExitCode.USAGE
        args = parser.parse_args(argv)
        if is_spare():
            if args._prepare is not None:
                args._prepare(args)
            if not wait_for_turn():
                return ExitCode.OK  # a spare the supervisor no longer needs (moirs.standby)
        return _run(args)
    except KeyboardInterrupt:
        return _interrupted()


def _sigint_during(run: Callable[[], int]) -> tuple[int, bool]:
    """``run()``, and whether a SIGINT came meanwhile, whoever handled it.

    A service's own handler (common/fabric/service.py) takes SIGINT as a stop and returns
    normally; the signal's number still reaches the wakeup fd, which Python's C-level handler
    writes whatever the Python-level one does.
    """
    reader, writer = socket.socketpair()
    reader.setblocking(False)
    writer.setblocking(False)
    previous = signal.set_wakeup_fd(writer.fileno(), warn_on_full_buffer=False)
    try:
        code = run()
    finally:
        signal.set_wakeup_fd(previous)
        try:
            seen = reader.recv(512)
        except BlockingIOError:
            seen = b""
        reader.close()
        writer.close()
    return code, signal.SIGINT in seen


def _run(args: argparse.Namespace) -> int:
    from common.fabric.exceptions import MoirsError

    try:
        # (set_wakeup_fd works in the main thread only; a test may run main in another)
        if args.command in _INTERACTIVE_SERVICES and threading.current_thread() is (
            threading.main_thread()
        ):
            code, interrupted = _sigint_during(lambda: int(args._run(args) or 0))
            return _interrupted() if interrupted else code
        return int(args._run(args) or 0)
    except MoirsError as exc:
        code = exit_code_of(exc)
        if getattr(args, "json", False):
            print(json.dumps(error_document(exc, code)), flush=True)
        print(f"moirs {args.command}: error: {exc}", file=sys.stderr)
        return code
