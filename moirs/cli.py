"""The ``moirs`` console script.

Every sub-command is a module that exposes two functions::

    def add_arguments(parser: argparse.ArgumentParser) -> None: ...
    def run(args: argparse.Namespace) -> int: ...

Modules are imported lazily, only for the command that runs, so that a light
command such as ``moirs urdf`` does not pay for importing Zenoh or OMPL.
A bad argument exits with status 2 and a one-line error on stderr, as argparse
does; a :class:`common.fabric.exceptions.MoirsError` raised by ``run`` does the same, with the
error's ``exit_status`` if it has one (1: the router cannot be reached or nobody answered).
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

__all__ = ["COMMANDS", "main"]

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
    "replay": ("services.recorder.replay_cli", "republish an MCAP recording into Zenoh"),
    "export": ("moirs.commands.export", "a recording as a rosbag2 (MCAP storage, CDR)"),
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


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # type: ignore[override]
        # One line, status 2, as design.md §5 asks for every command.
        self.exit(2, f"{self.prog}: error: {message}\n")


def _command_from_argv(argv: Sequence[str]) -> str | None:
    for token in argv:
        if not token.startswith("-"):
            return token
    return None


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    parser = _Parser(
        prog="moirs",
        description="moirs: plug-and-play software for modular, reconfigurable robot arms.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True
    for name, (module_path, help_text) in COMMANDS.items():
        cmd_parser = sub.add_parser(name, help=help_text, description=help_text)
        if only is None or name == only:
            module = importlib.import_module(module_path)
            module.add_arguments(cmd_parser)
            cmd_parser.set_defaults(_run=module.run)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    from common.fabric.exceptions import MoirsError

    argv = list(sys.argv[1:] if argv is None else argv)
    name = _command_from_argv(argv)
    parser = build_parser(only=name if name in COMMANDS else None)
    args = parser.parse_args(argv)
    try:
        return int(args._run(args) or 0)
    except MoirsError as exc:
        print(f"moirs {args.command}: error: {exc}", file=sys.stderr)
        # 1 when the system cannot be reached or does not answer (issue 17), else 2
        return int(getattr(exc, "exit_status", 2))
    except KeyboardInterrupt:
        return 130
