"""The supervisor of ``moirs up``: starts its children, restarts a crashed one with back-off,
and stops them in reverse start order, waiting for one that is still finishing its work.

A :class:`Child` is one process (``python -m moirs <command> ...``) with its log file; in a
fleet (``moirs up --fleet N``) each child also names the robot (cell) it serves. Once a
child has run :attr:`Supervisor.SPARE_AFTER_S`, the supervisor keeps a warm spare of it
(:mod:`moirs.standby`: imported and waiting, with no Zenoh session), and a crash is replaced
by that spare instead of a cold start: the interpreter and the imports are what take a
restarted service seconds on a busy computer.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO

from common.fabric.service import SUPERVISOR_ENV
from moirs.standby import GO, STANDBY_ENV

__all__ = ["WAIT_NOTE_S", "Child", "Supervisor"]

#: seconds between the lines that say a clean stop is still waiting for a child
WAIT_NOTE_S = 5.0


def _die_with_parent() -> None:
    """In the child, before exec: SIGTERM when ``moirs up`` dies, even by SIGKILL (Linux).

    A clean stop never needs it; it is what keeps a killed supervisor from leaving orphans.
    """
    if sys.platform.startswith("linux"):
        import ctypes

        pr_set_pdeathsig = 1
        ctypes.CDLL(None, use_errno=True).prctl(pr_set_pdeathsig, signal.SIGTERM, 0, 0, 0)


@dataclass
class Child:
    """One supervised process. ``restarts`` counts crashes it was restarted after."""

    name: str
    argv: list[str]
    log_path: Path
    process: subprocess.Popen[bytes] | None = None
    restarts: int = 0
    next_start_s: float = 0.0
    started_s: float = 0.0  # monotonic time of the last start
    #: a value that changes while the child makes progress (the recorder: its file's size);
    #: a clean stop waits for such a child as long as it keeps changing
    progress: Callable[[], object] | None = None
    #: the last stop had to SIGKILL it
    killed: bool = False
    #: the robot (cell) it serves in a fleet; "" when ``moirs up`` runs one robot
    robot: str = ""
    #: a warm spare waiting for its turn (:mod:`moirs.standby`), or None
    spare: subprocess.Popen[bytes] | None = None
    #: how many of the starts were a spare's promotion rather than a cold start
    promotions: int = 0
    #: monotonic time before which no spare is started (set after a spare died by itself)
    spare_due_s: float = 0.0
    #: the last start was a spare's promotion: the child is up, its next spare may come soon
    promoted: bool = False
    #: monotonic time its service last said ``ready`` (``moirs up`` sets it from the status
    #: board; 0.0 where nobody tells): a child that got there is not in a crash loop
    ready_s: float = 0.0
    #: monotonic times of its recent exits (the last :attr:`Supervisor.LOOP_EXITS`)
    exits_s: list[float] = field(default_factory=list)
    _log: IO[bytes] | None = field(default=None, repr=False)
    _spare_log: IO[bytes] | None = field(default=None, repr=False)

    @property
    def ready_since_start(self) -> bool:
        """Its service said ``ready`` since the last start."""
        return self.ready_s >= self.started_s > 0.0

    @property
    def label(self) -> str:
        """``name``, or ``robot/name`` in a fleet: unique among one supervisor's children."""
        return f"{self.robot}/{self.name}" if self.robot else self.name

    def start(self) -> None:
        """Start the child: its spare takes over if it has one, else a cold start."""
        self.started_s = time.monotonic()
        if self._log is not None:
            self._log.close()  # the previous process's handle; it has exited
            self._log = None
        spare, self.spare = self.spare, None
        if spare is not None and spare.poll() is None and spare.stdin is not None:
            try:
                spare.stdin.write(GO)
                spare.stdin.close()
            except OSError:  # it died just now: start cold
                pass
            else:
                self.process, self._log, self._spare_log = spare, self._spare_log, None
                self.promotions += 1
                self.promoted = True
                return
        self._drop(spare, self._spare_log)
        self._spare_log = None
        self.promoted = False
        self._log = self.log_path.open("ab")
        self.process = self._popen(self._log, standby=False)

    def start_spare(self) -> None:
        """Start a spare for the next crash (a no-op while one is waiting)."""
        if self.spare is not None and self.spare.poll() is None:
            return
        self._drop(self.spare, self._spare_log)
        self._spare_log = self.log_path.open("ab")
        self.spare = self._popen(self._spare_log, standby=True)

    def drop_spare(self) -> None:
        self._drop(self.spare, self._spare_log)
        self.spare, self._spare_log = None, None

    def _popen(self, log: IO[bytes], *, standby: bool) -> subprocess.Popen[bytes]:
        # A child whose death signal is lost, or whose clean stop hangs without its
        # router, still goes (common.fabric.service: SUPERVISOR_ENV).
        env = {**os.environ, SUPERVISOR_ENV: str(os.getpid())}
        if standby:
            env[STANDBY_ENV] = "1"
        return subprocess.Popen(
            self.argv,
            stdout=log,
            stderr=subprocess.STDOUT,
            stdin=subprocess.PIPE if standby else subprocess.DEVNULL,
            # Own process group: a terminal's Ctrl-C reaches only us, and we stop the
            # children in order; killpg also takes any grandchildren.
            start_new_session=True,
            preexec_fn=_die_with_parent,
            env=env,
        )

    @staticmethod
    def _drop(spare: subprocess.Popen[bytes] | None, log: IO[bytes] | None) -> None:
        if spare is not None:
            if spare.stdin is not None:
                with contextlib.suppress(OSError):
                    spare.stdin.close()  # its EOF: a spare that reads it ends quietly
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(spare.pid, signal.SIGKILL)
            spare.wait()
        if log is not None:
            log.close()

    def stop(
        self,
        timeout_s: float,
        *,
        force: threading.Event | None = None,
        on_wait: Callable[[Child, float], None] | None = None,
    ) -> float:
        """SIGTERM, then SIGKILL after ``timeout_s`` without progress; returns the seconds it took.

        A child without a :attr:`progress` probe gets ``timeout_s`` in all. One with a probe
        (the recorder) is waited for as long as the probe's value keeps changing: a recorder
        with a long backlog is finishing its file, and killing it would cut the file off.
        ``force`` (a second Ctrl-C) kills at once; ``on_wait(child, elapsed_s)`` is called
        every :data:`WAIT_NOTE_S` while the wait goes on.
        """
        self.drop_spare()
        proc = self.process
        t0 = time.monotonic()
        self.killed = False
        if proc is None:
            return 0.0
        if proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGTERM)
            seen = self._progress_value()
            last_change = next_note = t0
            while True:
                try:
                    proc.wait(0.2)
                    break
                except subprocess.TimeoutExpired:
                    pass
                now = time.monotonic()
                value = self._progress_value()
                if value != seen:
                    seen, last_change = value, now
                if (force is not None and force.is_set()) or now - last_change >= timeout_s:
                    with contextlib.suppress(ProcessLookupError):
                        os.killpg(proc.pid, signal.SIGKILL)
                    proc.wait()
                    self.killed = True
                    break
                if on_wait is not None and now >= next_note + WAIT_NOTE_S:
                    next_note = now
                    on_wait(self, now - t0)
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(proc.pid, signal.SIGKILL)  # grandchildren left behind, if any
        if self._log is not None:
            self._log.close()
        return time.monotonic() - t0

    def _progress_value(self) -> object:
        """What the probe says now, with the child's CPU time: both still moving is progress."""
        if self.progress is None:
            return None
        return (self.progress(), _cpu_ticks(self.process.pid if self.process else None))


def _cpu_ticks(pid: int | None) -> int | None:
    """User + system CPU ticks of ``pid`` (Linux ``/proc``), or None where unknown."""
    if pid is None:
        return None
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return int(fields[11]) + int(fields[12])  # utime, stime (fields 14, 15 of stat)
    except (OSError, IndexError, ValueError):
        return None


class Supervisor:
    """Starts children in order, restarts crashed ones with back-off, stops them in reverse."""

    #: the delays before each restart in a row; a child healthy since its last start (it ran
    #: :attr:`HEALTHY_S`, or said ``ready``) gets the first one, a crash loop the longer ones.
    #: A SIGKILL from outside looks like a crash, so readiness is what tells them apart: a
    #: service killed three times in 9 s (the chaos run's) is restarted at once each time.
    BACKOFF_S = (0.0, 1.0, 2.0, 5.0)
    #: a child that ran this long since its last start is healthy: its back-off starts over
    HEALTHY_S = 10.0
    #: this many exits within :attr:`LOOP_WINDOW_S` are a crash loop even for a child that
    #: said ``ready`` each time (a request that crashes it): then the back-off holds
    LOOP_EXITS = 6
    LOOP_WINDOW_S = 60.0
    STOP_TIMEOUT_S = 8.0
    #: a child's spare is started this long after the child, so never beside a cold start
    #: (the whole system's bring-up, or a crash loop's restarts)
    SPARE_AFTER_S = 10.0
    #: after a spare took over, the next one follows once the new child is ready, or this
    #: soon at the latest: a second crash within seconds (the chaos run's kills) finds a
    #: spare again, if only one still importing, which is a head start on a cold start
    SPARE_AGAIN_S = 2.0
    #: a spare that exited by itself (it could not start) is tried again this much later
    SPARE_RETRY_S = 30.0
    #: spares that are not replacing a promoted one start this far apart: four importing at
    #: once hold both cores for seconds, and a 250 Hz bus beside them missed 30-40 cycles in
    #: that burst, its timing thread waiting for a GIL whose holder was preempted (issue 22)
    SPARE_STAGGER_S = 3.0

    def __init__(self, children: list[Child], *, spares: bool = True) -> None:
        self.children = children
        #: keep a warm spare of each child (``moirs up --no-spares`` turns it off)
        self.spares = spares
        self.stopping = threading.Event()
        #: kill whatever is still stopping (a second Ctrl-C)
        self.force = threading.Event()
        self._last_spare_s = -float("inf")  # monotonic time the last spare was started

    def start(self) -> None:
        for child in self.children:
            child.start()

    def poll(self) -> list[str]:
        """Restart whatever died; returns notes for the user."""
        notes = []
        now = time.monotonic()
        for child in self.children:
            proc = child.process
            running = proc is not None and proc.poll() is None
            if running and child.restarts and now - child.started_s >= self.HEALTHY_S:
                child.restarts = 0
            if child.spare is not None and child.spare.poll() is not None:
                notes.append(f"{child.label}'s spare exited with status {child.spare.returncode}")
                child.drop_spare()
                child.spare_due_s = now + self.SPARE_RETRY_S  # one that cannot start: no loop
            if (
                running
                and self.spares
                and child.spare is None
                and not self.stopping.is_set()
                and now >= max(child.started_s + self._spare_after(child), child.spare_due_s)
                and (child.promoted or now >= self._last_spare_s + self.SPARE_STAGGER_S)
            ):
                child.start_spare()
                self._last_spare_s = now
            if proc is None or proc.poll() is None or self.stopping.is_set():
                continue
            if child.next_start_s == 0.0:
                delay = self._restart_delay(child, now)
                child.next_start_s = now + delay
                how = "its spare takes over" if child.spare is not None else "restarting"
                notes.append(
                    f"{child.label} exited with status {proc.returncode}; {how} in "
                    f"{delay:g} s (see {child.log_path})"
                )
            if now >= child.next_start_s:
                child.restarts += 1
                child.next_start_s = 0.0
                child.start()
        return notes

    def _restart_delay(self, child: Child, now: float) -> float:
        """The back-off before restarting ``child``, which exited at ``now``."""
        child.exits_s = [*child.exits_s, now][-self.LOOP_EXITS :]
        looping = (
            len(child.exits_s) == self.LOOP_EXITS and now - child.exits_s[0] <= self.LOOP_WINDOW_S
        )
        if child.ready_since_start and not looping:
            child.restarts = 0  # it was up and serving: killed, not a crash loop
        return self.BACKOFF_S[min(child.restarts, len(self.BACKOFF_S) - 1)]

    def _spare_after(self, child: Child) -> float:
        if not child.promoted:
            return self.SPARE_AFTER_S
        return 0.0 if child.ready_since_start else self.SPARE_AGAIN_S

    def stop(self, on_wait: Callable[[Child, float], None] | None = None) -> dict[str, float]:
        """Stop every child, last started first; returns each one's seconds to stop, by label.

        A child with a progress probe is not killed while it makes progress (see
        :meth:`Child.stop`); :attr:`force` (set by a second Ctrl-C) kills what is left.
        """
        self.stopping.set()
        return {
            child.label: child.stop(self.STOP_TIMEOUT_S, force=self.force, on_wait=on_wait)
            for child in reversed(self.children)
        }
