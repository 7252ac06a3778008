"""``moirs up``'s supervisor (issue 11): a crashed service is restarted with back-off, and the
back-off starts over once the restarted service has run for a healthy period."""

from __future__ import annotations

import sys
import time
from pathlib import Path

from moirs.commands.supervisor import Child, Supervisor


def _poll_until(supervisor: Supervisor, pred, timeout_s: float = 10.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not pred():
        assert time.monotonic() < deadline, "timed out"
        supervisor.poll()
        time.sleep(0.02)


def test_back_off_grows_on_crashes_and_resets_after_a_healthy_period(tmp_path: Path) -> None:
    flag = tmp_path / "crash"
    flag.write_text("")
    # crashes (status 70, as an unrecoverable actuator bus) while the flag file exists
    code = f"import os, sys, time\nif os.path.exists({str(flag)!r}): sys.exit(70)\ntime.sleep(60)\n"
    child = Child("bus", [sys.executable, "-c", code], tmp_path / "bus.log")
    supervisor = Supervisor([child])
    supervisor.BACKOFF_S = (0.05, 0.1, 0.2, 0.4)  # type: ignore[misc]
    supervisor.HEALTHY_S = 1.5  # type: ignore[misc]
    supervisor.start()
    try:
        _poll_until(supervisor, lambda: child.restarts >= 2)
        flag.unlink()  # it runs now; a child started just before may still be on its way out
        _poll_until(
            supervisor,
            lambda: (
                child.process is not None
                and child.process.poll() is None
                and time.monotonic() - child.started_s >= 0.5  # a crashing one is gone by then
            ),
        )
        supervisor.poll()
        assert child.restarts >= 2  # not yet healthy: the back-off is still high
        time.sleep(supervisor.HEALTHY_S)
        supervisor.poll()
        assert child.restarts == 0  # healthy for HEALTHY_S: the back-off starts over
        flag.write_text("")
        child.process.kill()  # type: ignore[union-attr]
        child.process.wait()  # type: ignore[union-attr]
        notes = supervisor.poll()
        assert len(notes) == 1 and "restarting in 0.05 s" in notes[0], notes
    finally:
        supervisor.stop()
