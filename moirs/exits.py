"""Exit codes of every ``moirs`` command, one per class of outcome, and the JSON error shape.

A script tells "fix your command line" (2) from "the system said no" (3) from "there is no
system" (1) by the code alone, the same for every command::

    moirs plan --joints 60,-30,45 --deg --execute --json; echo $?

With ``--json`` an error is also one JSON object on stdout,
``{"error": {"kind": ..., "message": ..., "details": {...}}}``, beside the usual one line on
stderr. This module imports nothing heavy: ``moirs --help`` reads it.
"""

from __future__ import annotations

import enum
from collections.abc import Mapping
from typing import Any

from common.fabric.exceptions import MoirsError

__all__ = ["EXIT_TABLE", "ExitCode", "Outcome", "Refused", "error_document", "exit_code_of"]


class ExitCode(enum.IntEnum):
    OK = 0
    #: no router at --connect, or nobody answered within the reply timeout
    UNREACHABLE = 1
    #: a bad flag, value or input file
    USAGE = 2
    #: the system answered no: an error reply (no_model, unreachable, goal_in_collision, ...),
    #: the actuator bus refused a trajectory, the simulator refused a plug
    REFUSED = 3
    #: the command ran and found nothing: ``moirs design`` with no feasible arm
    NO_SOLUTION = 4
    #: an executed motion was stopped before its end (a stop, a model change)
    STOPPED = 5
    #: an executed motion ended in a fault
    FAULT = 6
    #: ``moirs status --wait``: the system was reached but was not ready in time
    NOT_READY = 7
    #: Ctrl-C (128 + SIGINT, as a shell reports it)
    INTERRUPTED = 130


#: (code, class) rows for the docs (docs/cli.md is generated from them)
EXIT_TABLE: tuple[tuple[int, str], ...] = (
    (0, "done (for `plan --execute`: the motion ended at its goal)"),
    (
        1,
        "cannot reach the system: no Zenoh router at `--connect`, or nobody answered within "
        "the reply timeout (`--reply-timeout`)",
    ),
    (2, "bad usage: a flag, value or input file the command cannot take"),
    (
        3,
        "refused by the system: an error reply (`no_model`, `unreachable`, `goal_in_collision`, "
        "...), the actuator bus refused the trajectory, the simulator refused a plug",
    ),
    (4, "no solution: `moirs design` found no feasible arm"),
    (5, "stopped: an executed motion was stopped before its end"),
    (6, "fault: an executed motion ended in a fault"),
    (
        7,
        "not ready: `moirs status --wait S` reached the system, which was not ready on the "
        "current model within S s",
    ),
    (130, "interrupted (Ctrl-C): one line `interrupted`, every worker gone"),
)


class Refused(MoirsError):
    """The system answered no; ``kind`` is the error kind, ``details`` what came with it."""

    exit_status = ExitCode.REFUSED

    def __init__(self, kind: str, message: str, details: Mapping[str, Any] | None = None) -> None:
        super().__init__(message)
        self.kind = kind
        self.details = dict(details or {})


class Outcome(MoirsError):
    """A command that ran to its end with an answer other than success (exit 4, 5 or 6)."""

    def __init__(
        self, kind: str, message: str, code: ExitCode, details: Mapping[str, Any] | None = None
    ) -> None:
        super().__init__(message)
        self.kind = kind
        self.exit_status = int(code)
        self.details = dict(details or {})


def exit_code_of(exc: BaseException) -> int:
    """The exit code of an error raised by a command's ``run``."""
    status = getattr(exc, "exit_status", None)
    if isinstance(status, int):
        return int(status)
    kind = getattr(exc, "kind", None)
    if kind == "timeout":
        return ExitCode.UNREACHABLE
    if isinstance(kind, str) and kind != "bad_request":
        # an error reply of a service (no_model, goal_in_collision, ...)
        return ExitCode.REFUSED
    return ExitCode.USAGE


def _kind_of(exc: BaseException, code: int) -> str:
    kind = getattr(exc, "kind", None)
    if isinstance(kind, str):
        return kind
    if code == ExitCode.UNREACHABLE:
        return "router_unreachable" if type(exc).__name__ == "RouterUnreachable" else "timeout"
    return "usage" if code == ExitCode.USAGE else type(exc).__name__


def error_document(exc: BaseException | str, code: int | None = None) -> dict[str, Any]:
    """``{"error": {"kind", "message", "details", "exit_code"}}`` for ``--json`` output."""
    if isinstance(exc, str):
        status = int(ExitCode.USAGE if code is None else code)
        return {"error": {"kind": "usage", "message": exc, "details": {}, "exit_code": status}}
    status = exit_code_of(exc) if code is None else code
    message = getattr(exc, "message", None) or str(exc)
    details: dict[str, Any] = dict(getattr(exc, "details", None) or {})
    for name in ("token", "token_index", "position", "rule", "positions"):
        value = getattr(exc, name, None)
        if value is not None:
            details[name] = list(value) if isinstance(value, tuple) else value
    return {
        "error": {
            "kind": _kind_of(exc, status),
            "message": message,
            "details": details,
            "exit_code": int(status),
        }
    }
