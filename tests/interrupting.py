"""Ctrl-C a ``moirs`` subprocess as a terminal does, and check that it ended cleanly.

Used by tests/cli/test_cli_interrupt.py and tests/cli/test_cli_plan_execute.py.
"""

from __future__ import annotations

import os
import queue
import re
import signal
import subprocess
import threading
import time
from dataclasses import dataclass

from tests.conftest import MOIRS, REPO

__all__ = ["Interrupted", "assert_clean", "interrupt"]

#: a record of logging's format in common/fabric/session.py: "2026-12-17 17:45:14,887 name LEVEL"
LOG_RECORD = re.compile(r"^\d{4}-\d\d-\d\d \d\d:\d\d:\d\d,\d{3} \S+ (DEBUG|INFO|WARNING) ")


@dataclass
class Interrupted:
    returncode: int
    before: str  # what it printed up to its "at work" line
    after: str  # what it printed after the SIGINT
    group_left: bool  # a process of its group still alive after it exited


def interrupt(argv: list[str], ready: str, env: dict[str, str] | None = None) -> Interrupted:
    """Run ``moirs ARGV``, wait for a line holding ``ready``, Ctrl-C it, wait for its end."""
    proc = subprocess.Popen(
        [*MOIRS, *argv],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=env,
        cwd=REPO,
        start_new_session=True,  # its own process group, as a shell's foreground job
    )
    lines: queue.Queue[str | None] = queue.Queue()

    def pump() -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            lines.put(line)
        lines.put(None)

    threading.Thread(target=pump, daemon=True).start()
    before: list[str] = []
    try:
        deadline = time.monotonic() + 600.0  # the first numba compile on a loaded box
        while True:
            line = lines.get(timeout=max(0.0, deadline - time.monotonic()))
            assert line is not None, f"exited ({proc.wait()}) before {ready!r}: {before}"
            before.append(line)
            if ready in line:
                break
        os.killpg(proc.pid, signal.SIGINT)
        proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    after: list[str] = []
    while (line := lines.get(timeout=10)) is not None:
        after.append(line)
    try:
        os.killpg(proc.pid, 0)
        group_left = True
    except ProcessLookupError:
        group_left = False
    if group_left:
        os.killpg(proc.pid, signal.SIGKILL)
    return Interrupted(proc.returncode, "".join(before), "".join(after), group_left)


def assert_clean(result: Interrupted, *also: str, progress: str = "") -> None:
    """Exit 130, one ``interrupted`` line and nothing after the SIGINT but the lines ``also``
    (what the command says it does on the way out), progress lines matching ``progress`` (a
    regular expression: the work may report once more before the signal lands), viser's own
    goodbye and, for a command that is a service (the live view), its log records."""
    assert result.returncode == 130, result
    lines = [line for line in result.after.strip().splitlines() if line]
    assert lines.count("interrupted") == 1, result.after
    others = [
        line
        for line in lines
        if line != "interrupted"
        and not LOG_RECORD.match(line)
        and not (progress and re.match(progress, line))
    ]
    assert set(others) <= {*also, "(viser) Server stopped"}, result.after
    assert not result.group_left, "a process of the command outlived it"
