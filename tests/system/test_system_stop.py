"""``moirs up``'s clean stop (issue 21 item 5): a child that is still finishing its work is not
cut off.

On an overloaded machine the recorder falls behind, and on Ctrl-C it still has a backlog to
write before its file is complete. The supervisor used to SIGKILL it after ``STOP_TIMEOUT_S``
and the recording lost its summary. Now a child with a progress probe (the recorder: the size
of its file) is waited for as long as the probe moves, and killed only once it stops moving
or a second Ctrl-C says so. Real processes, real signals, a real file that grows.
"""

from __future__ import annotations

import sys
import threading
from pathlib import Path

import pytest

from moirs.commands import supervisor as supervisor_module
from moirs.commands.supervisor import Child, Supervisor

#: a child that, on SIGTERM, appends a line every 0.1 s for ``SECONDS`` s, then exits 0; with
#: ``HANG`` it appends one line and then sleeps without a sound (a hung writer)
_FINISHER = """
import signal, sys, time
path, seconds, hang = sys.argv[1], float(sys.argv[2]), sys.argv[3] == "hang"
stopping = []
signal.signal(signal.SIGTERM, lambda *_: stopping.append(1))
open(path, "w").write("up\\n")
while not stopping:
    time.sleep(0.02)
end = time.monotonic() + seconds
with open(path, "a") as f:
    while time.monotonic() < end:
        f.write("backlog\\n"); f.flush()
        if hang:
            time.sleep(3600)
        time.sleep(0.1)
    f.write("done\\n")
"""


def _child(tmp_path: Path, seconds: float, *, hang: bool = False, probe: bool = True) -> Child:
    out = tmp_path / "out.txt"
    argv = [sys.executable, "-c", _FINISHER, str(out), str(seconds), "hang" if hang else "-"]
    child = Child("record", argv, tmp_path / "record.log")
    if probe:
        child.progress = lambda: out.stat().st_size if out.exists() else -1
    return child


def _started(child: Child, tmp_path: Path) -> None:
    child.start()
    out = tmp_path / "out.txt"
    # a token of the child's own: its SIGTERM handler is in place once it wrote "up"
    assert child.process is not None
    for _ in range(3000):
        if out.exists() and out.read_text().startswith("up"):
            return
        assert child.process.poll() is None, "the child died before it was up"
        threading.Event().wait(0.01)
    raise AssertionError("the child never came up")


def test_a_child_that_makes_progress_is_waited_for_past_the_timeout(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(supervisor_module, "WAIT_NOTE_S", 0.5)
    child = _child(tmp_path, seconds=2.5)
    supervisor = Supervisor([child])
    supervisor.STOP_TIMEOUT_S = 0.8  # type: ignore[misc]
    _started(child, tmp_path)
    notes: list[float] = []
    took = supervisor.stop(on_wait=lambda _c, elapsed_s: notes.append(elapsed_s))
    assert not child.killed
    assert child.process is not None and child.process.returncode == 0
    assert (tmp_path / "out.txt").read_text().endswith("done\n")
    assert took["record"] >= 2.5  # three times the timeout: it was waited for
    assert notes and all(0.5 <= n <= took["record"] for n in notes)  # it said it waited


def test_without_a_probe_the_timeout_still_kills(tmp_path: Path) -> None:
    child = _child(tmp_path, seconds=30, probe=False)
    supervisor = Supervisor([child])
    supervisor.STOP_TIMEOUT_S = 0.8  # type: ignore[misc]
    _started(child, tmp_path)
    took = supervisor.stop()
    assert child.killed
    assert 0.8 <= took["record"] < 15
    assert not (tmp_path / "out.txt").read_text().endswith("done\n")


def test_a_hung_child_is_killed_once_its_progress_stops(tmp_path: Path) -> None:
    child = _child(tmp_path, seconds=30, hang=True)
    supervisor = Supervisor([child])
    supervisor.STOP_TIMEOUT_S = 0.8  # type: ignore[misc]
    _started(child, tmp_path)
    took = supervisor.stop()
    assert child.killed
    assert 0.8 <= took["record"] < 15


def test_a_second_ctrl_c_cuts_a_long_finish_off(tmp_path: Path) -> None:
    child = _child(tmp_path, seconds=60)
    supervisor = Supervisor([child])
    supervisor.STOP_TIMEOUT_S = 0.8  # type: ignore[misc]
    _started(child, tmp_path)
    # The second Ctrl-C comes while the child is visibly busy finishing (two lines written).
    out = tmp_path / "out.txt"

    def second_ctrl_c() -> None:
        while out.read_text().count("backlog") < 2:
            threading.Event().wait(0.02)
        supervisor.force.set()

    forcing = threading.Thread(target=second_ctrl_c)
    forcing.start()
    took = supervisor.stop()
    forcing.join()
    assert child.killed
    assert took["record"] < 30
    assert not out.read_text().endswith("done\n")
