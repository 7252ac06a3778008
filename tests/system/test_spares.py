"""``moirs up``'s warm spares (issue 21 item 6, the chaos run's ``ready`` invariant): a crashed
service is replaced by a spare that has already started its interpreter and imported its
modules, and that held no Zenoh session while it waited.

Real processes (``python -m moirs modelgen``), a real router in this process, real signals.
"""

from __future__ import annotations

import contextlib
import itertools
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import zenoh

from common.fabric import keys
from common.fabric.readiness import StatusBoard
from moirs.commands.supervisor import Child, Supervisor
from moirs.standby import STANDBY_ENV
from tests.conftest import wait_for


def _sockets(pid: int) -> list[str]:
    links = []
    for fd in os.listdir(f"/proc/{pid}/fd"):
        with contextlib.suppress(OSError):  # an fd closed meanwhile
            links.append(os.readlink(f"/proc/{pid}/fd/{fd}"))
    return [link for link in links if link.startswith("socket:")]


def _waiting(proc: subprocess.Popen[bytes]) -> bool:
    """Blocked reading its stdin pipe: imported, parsed and waiting for its turn."""
    try:
        return "pipe_read" in Path(f"/proc/{proc.pid}/wchan").read_text()
    except OSError:
        return False


def _sleeper(tmp_path: Path, name: str) -> Child:
    """A child that sleeps a minute: a service that never says anything."""
    argv = [sys.executable, "-c", "import time; time.sleep(60)"]
    return Child(name, argv, tmp_path / f"{name}.log")


def _modelgen(router: object, tmp_path: Path) -> Child:
    argv = [sys.executable, "-m", "moirs", "modelgen", "--connect", router.endpoint]  # type: ignore[attr-defined]
    return Child("modelgen", argv, tmp_path / "modelgen.log")


def test_a_killed_service_is_replaced_by_its_spare(
    zenoh_router: object, subprocess_env: dict[str, str], tmp_path: Path, monkeypatch
) -> None:
    for name, value in subprocess_env.items():
        monkeypatch.setenv(name, value)
    session = zenoh.open(zenoh_router.client_config())  # type: ignore[attr-defined]
    child = _modelgen(zenoh_router, tmp_path)
    supervisor = Supervisor([child])
    supervisor.SPARE_AFTER_S = 0.0  # type: ignore[misc]
    board = StatusBoard(session, keys.DEFAULT_ROBOT)
    try:
        supervisor.start()
        wait_for(lambda: "modelgen" in board.statuses(), 60, "modelgen's first status")
        first = child.process
        assert first is not None
        wait_for(
            lambda: (
                (supervisor.poll() or True) and child.spare is not None and _waiting(child.spare)
            ),
            60,
            "a spare waiting for its turn",
        )
        spare = child.spare
        assert spare is not None and spare.pid != first.pid
        # a waiting spare is not on the network: no socket, so no session and no token
        assert _sockets(spare.pid) == [], _sockets(spare.pid)
        assert "modelgen" in board.alive()

        first.send_signal(signal.SIGKILL)
        first.wait()
        # the dead session's status goes with its token: nobody is told the dead one is ready
        wait_for(lambda: "modelgen" not in board.alive(), 10, "the token's end")
        assert "modelgen" not in board.statuses()
        notes: list[str] = []
        wait_for(
            lambda: bool(notes.extend(supervisor.poll()) or child.promotions), 10, "a take-over"
        )
        assert child.process is spare and child.promotions == 1
        assert any("its spare takes over" in note for note in notes), notes
        wait_for(  # a service now, not a spare: its stdin is /dev/null as a cold start's
            lambda: os.readlink(f"/proc/{spare.pid}/fd/0") == os.devnull, 10, "stdin /dev/null"
        )
        wait_for(lambda: "modelgen" in board.statuses(), 30, "the spare's status as the service")
        assert "modelgen" in board.alive() and _sockets(spare.pid)
        assert child.restarts == 1
        # after a take-over the next spare comes soon (SPARE_AGAIN_S), not SPARE_AFTER_S later
        supervisor.SPARE_AFTER_S, supervisor.SPARE_AGAIN_S = 3600.0, 0.0  # type: ignore[misc]
        wait_for(
            lambda: (
                (supervisor.poll() or True) and child.spare is not None and _waiting(child.spare)
            ),
            60,
            "the next spare",
        )
    finally:
        supervisor.stop()
        board.close()
        session.close()
    assert child.spare is None
    assert child.process is not None and child.process.poll() is not None


def test_a_spare_that_is_not_needed_ends_quietly(
    zenoh_router: object, subprocess_env: dict[str, str], tmp_path: Path
) -> None:
    argv = _modelgen(zenoh_router, tmp_path).argv
    env = {**subprocess_env, STANDBY_ENV: "1"}
    proc = subprocess.Popen(
        argv, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=env
    )
    try:
        wait_for(lambda: _waiting(proc), 60, "the spare waiting")
        assert _sockets(proc.pid) == []
        out, _ = proc.communicate(b"", timeout=30)  # an EOF: the supervisor went away
    finally:
        proc.kill()
    assert proc.returncode == 0, out
    assert b"modelgen up" not in out and b"Traceback" not in out, out


def test_no_spares_means_cold_restarts(tmp_path: Path) -> None:
    child = _sleeper(tmp_path, "sleeper")
    supervisor = Supervisor([child], spares=False)
    supervisor.SPARE_AFTER_S = 0.0  # type: ignore[misc]
    try:
        supervisor.start()
        for _ in range(5):
            supervisor.poll()
        assert child.spare is None
        assert child.process is not None
        child.process.kill()
        child.process.wait()
        wait_for(lambda: (supervisor.poll() or True) and child.restarts == 1, 10, "a restart")
        assert child.promotions == 0
    finally:
        supervisor.stop()


def test_spares_start_one_at_a_time(tmp_path: Path) -> None:
    """The first spares of a cell start :attr:`Supervisor.SPARE_STAGGER_S` apart, not four
    importing at once beside a 250 Hz bus; a promoted child's next spare does not wait."""
    children = [_sleeper(tmp_path, f"sleeper{i}") for i in range(3)]
    supervisor = Supervisor(children)
    supervisor.SPARE_AFTER_S, supervisor.SPARE_STAGGER_S = 0.0, 0.6  # type: ignore[misc]
    supervisor.SPARE_AGAIN_S = 0.0  # type: ignore[misc]
    started: dict[str, float] = {}
    try:
        supervisor.start()

        def note_spares() -> bool:
            supervisor.poll()
            for child in children:
                if child.spare is not None:
                    started.setdefault(child.label, time.monotonic())
            return len(started) == len(children)

        wait_for(note_spares, 20, "a spare of each child")
        times = sorted(started.values())
        gaps = [b - a for a, b in itertools.pairwise(times)]
        assert all(gap >= 0.55 for gap in gaps), gaps  # one poll's rounding below 0.6 s
        # a take-over: the promoted child's next spare does not wait for the stagger, here
        # an hour, so that only the exemption can bring it
        supervisor.SPARE_STAGGER_S = 3600.0  # type: ignore[misc]
        first = children[0]
        assert first.process is not None
        first.process.kill()
        first.process.wait()
        wait_for(lambda: (supervisor.poll() or True) and first.promotions == 1, 10, "promotion")
        wait_for(lambda: (supervisor.poll() or True) and first.spare is not None, 10, "a spare")
    finally:
        supervisor.stop()


def test_a_spare_that_cannot_start_is_not_retried_in_a_loop(tmp_path: Path) -> None:
    # a child that runs as a service but exits 3 as a spare (as a broken install would)
    code = (
        "import os, sys, time\n"
        f"sys.exit(3) if os.environ.get({STANDBY_ENV!r}) else time.sleep(60)\n"
    )
    child = Child("odd", [sys.executable, "-c", code], tmp_path / "odd.log")
    supervisor = Supervisor([child])
    supervisor.SPARE_AFTER_S = 0.0  # type: ignore[misc]
    notes: list[str] = []
    try:
        supervisor.start()
        wait_for(lambda: bool(notes.extend(supervisor.poll()) or notes), 20, "the spare's end")
        for _ in range(20):  # a few seconds of polls: no second spare
            notes.extend(supervisor.poll())
            time.sleep(0.05)
        assert notes == ["odd's spare exited with status 3"], notes
        assert child.spare is None and child.process is not None
        assert child.process.poll() is None  # the service itself runs on
    finally:
        supervisor.stop()


def _kill_and_note(supervisor: Supervisor, child: Child, *, said_ready: bool) -> str:
    """SIGKILL ``child``'s process and return the supervisor's note on it, once restarted."""
    assert child.process is not None and child.process.poll() is None
    if said_ready:
        child.ready_s = time.monotonic()  # what moirs up does when its status says ready
    old = child.process
    old.kill()
    old.wait()
    notes: list[str] = []

    def restarted() -> bool:
        notes.extend(supervisor.poll())
        return child.process is not old

    wait_for(restarted, 10, "the restart")
    return notes[0]


def test_a_service_killed_after_it_was_ready_is_restarted_at_once(tmp_path: Path) -> None:
    """Readiness tells a SIGKILL from outside from a crash loop: no back-off for the first,
    the back-off (1 s, 2 s) for the second, and for a child that says ready but exits again
    and again (:attr:`Supervisor.LOOP_EXITS` times within a minute)."""
    child = _sleeper(tmp_path, "sleeper")
    supervisor = Supervisor([child], spares=False)
    supervisor.LOOP_EXITS = 4  # type: ignore[misc]
    try:
        supervisor.start()
        ready = [_kill_and_note(supervisor, child, said_ready=True) for _ in range(3)]
        assert all(" in 0 s " in note for note in ready), ready
        looping = _kill_and_note(supervisor, child, said_ready=True)
        assert " in 1 s " in looping, looping  # the 4th exit within a minute: a loop
        assert child.ready_since_start is False  # restarted; nothing said ready since
    finally:
        supervisor.stop()
    child = _sleeper(tmp_path, "crasher")
    supervisor = Supervisor([child], spares=False)
    try:
        supervisor.start()
        never_ready = [_kill_and_note(supervisor, child, said_ready=False) for _ in range(3)]
        delays = [note.split(" in ")[1].split(" s ")[0] for note in never_ready]
        assert delays == ["0", "1", "2"], never_ready
    finally:
        supervisor.stop()
