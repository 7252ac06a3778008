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
"""

from __future__ import annotations

import argparse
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
from types import FrameType
from typing import IO

from common.fabric.cli_types import number
from common.fabric.keys import DEFAULT_ROBOT
from common.fabric.service import SUPERVISOR_ENV

__all__ = ["DEFAULT_SEQUENCE", "Child", "Supervisor", "add_arguments", "run"]

#: paper section 5.2: the 3-DoF vertical-farm cell arm
DEFAULT_SEQUENCE = "H1-L3(pivot=90,port=45)-L1"
DEFAULT_LISTEN = "tcp/127.0.0.1:7447"
#: start order; a command that is not installed in COMMANDS is left out
SERVICES = ("sim", "discovery", "modelgen", "planner", "actuator-bus")
#: the certificate (role) of a child in --secure mode, where it is not the child's name
ROLE_OF = {"record": "recorder", "view": "viewer", "foxglove": "viewer", "ros2": "operator"}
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
    _log: IO[bytes] | None = field(default=None, repr=False)

    def start(self) -> None:
        self.started_s = time.monotonic()
        log = self.log_path.open("ab")
        self._log = log
        self.process = subprocess.Popen(
            self.argv,
            stdout=log,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            # Own process group: a terminal's Ctrl-C reaches only us, and we stop the
            # children in order; killpg also takes any grandchildren.
            start_new_session=True,
            preexec_fn=_die_with_parent,
            # A child whose death signal is lost, or whose clean stop hangs without its
            # router, still goes (common.fabric.service: SUPERVISOR_ENV).
            env={**os.environ, SUPERVISOR_ENV: str(os.getpid())},
        )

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

    BACKOFF_S = (0.5, 1.0, 2.0, 5.0)
    #: a child that ran this long since its last start is healthy: its back-off starts over
    HEALTHY_S = 30.0
    STOP_TIMEOUT_S = 8.0

    def __init__(self, children: list[Child]) -> None:
        self.children = children
        self.stopping = threading.Event()
        #: kill whatever is still stopping (a second Ctrl-C)
        self.force = threading.Event()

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
            if proc is None or proc.poll() is None or self.stopping.is_set():
                continue
            if child.next_start_s == 0.0:
                delay = self.BACKOFF_S[min(child.restarts, len(self.BACKOFF_S) - 1)]
                child.next_start_s = now + delay
                notes.append(
                    f"{child.name} exited with status {proc.returncode}; restarting in {delay:g} s "
                    f"(see {child.log_path})"
                )
            elif now >= child.next_start_s:
                child.restarts += 1
                child.next_start_s = 0.0
                child.start()
        return notes

    def stop(self, on_wait: Callable[[Child, float], None] | None = None) -> dict[str, float]:
        """Stop every child, last started first; returns each one's seconds to stop.

        A child with a progress probe is not killed while it makes progress (see
        :meth:`Child.stop`); :attr:`force` (set by a second Ctrl-C) kills what is left.
        """
        self.stopping.set()
        return {
            child.name: child.stop(self.STOP_TIMEOUT_S, force=self.force, on_wait=on_wait)
            for child in reversed(self.children)
        }


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--sequence", default=DEFAULT_SEQUENCE, help="the simulated arm")
    parser.add_argument(
        "--robot",
        default=os.environ.get("MOIRS_ROBOT", DEFAULT_ROBOT),
        help="robot name, the {robot} of every key (default: $MOIRS_ROBOT or arm)",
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


def _children(args: argparse.Namespace, endpoint: str, installed: set[str]) -> list[Child]:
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
    common = ["--robot", args.robot, "--connect", endpoint]
    children = []
    for name in wanted:
        extra = ["--sequence", args.sequence] if name == "sim" else []
        children.append(Child(name, [*base, name, *common, *extra], args.log_dir / f"{name}.log"))
    if args.view and "view" in installed:
        children.append(Child("view", [*base, "view", *common], args.log_dir / "view.log"))
    for extra_service in ("ros2", "foxglove"):  # issue 15: opt-in bridges
        if getattr(args, extra_service) and extra_service in installed:
            log_path = args.log_dir / f"{extra_service}.log"
            children.append(Child(extra_service, [*base, extra_service, *common], log_path))
    if not args.no_record and "record" in installed:
        children.insert(
            0,
            Child(
                "record",
                [*base, "record", *common, "-o", str(args.record)],
                args.log_dir / "record.log",
                # a recorder whose file still grows is finishing it: never cut it off
                progress=lambda: _recording_bytes(Path(args.record)),
            ),
        )
    if args.secure is not None:
        from common.fabric.certs import CertDir

        for child in children:
            role = ROLE_OF.get(child.name, child.name)
            child.argv += ["--config", str(CertDir(args.secure).client_config(role))]
    return children


def _print_recordings(record: Path) -> None:
    """Every file of this run's recording; a restarted recorder wrote NAME.1.mcap and so on."""
    from services.recorder.files import is_complete, run_files

    files = run_files(record)
    print(f"moirs up: recorded {len(files)} file(s):", flush=True)
    for path in files:
        state = (
            "complete"
            if is_complete(path)
            else f"cut off by a crash: `moirs record --recover {path} OUT.mcap` indexes it"
        )
        print(f"  {path} ({state})", flush=True)


def _recording_bytes(record: Path) -> int:
    from services.recorder.files import run_files

    total = 0
    for path in run_files(record):
        with contextlib.suppress(OSError):
            total += path.stat().st_size
    return total


def _stop_all(supervisor: Supervisor, record: Path | None) -> None:
    """Stop every child, saying how long the recorder takes to finish its file."""

    def on_wait(child: Child, elapsed_s: float) -> None:
        what = f"{child.name} to stop"
        if child.name == "record" and record is not None:
            size_mb = _recording_bytes(record) / 1e6
            what = f"the recorder to finish its file ({size_mb:.1f} MB so far)"
        print(
            f"moirs up: waiting {elapsed_s:.0f} s for {what}; Ctrl-C again cuts it off",
            flush=True,
        )

    took = supervisor.stop(on_wait)
    for child in supervisor.children:
        if child.name != "record" or child.name not in took:
            continue
        if child.killed:
            print(f"moirs up: the recorder was killed after {took['record']:.1f} s", flush=True)
        else:
            print(f"moirs up: the recorder finished its file in {took['record']:.1f} s", flush=True)


def run(args: argparse.Namespace) -> int:
    import zenoh

    from common.fabric.zenoh_conf import make_config
    from common.model.sequence import parse_sequence
    from moirs.cli import COMMANDS
    from services.recorder.files import part_path

    parse_sequence(args.sequence)  # a bad sequence fails here, with its message, exit 2
    args.log_dir.mkdir(parents=True, exist_ok=True)
    if args.record is None:
        args.record = args.log_dir / time.strftime("moirs-%Y%m%d-%H%M%S.mcap")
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
    supervisor = Supervisor(_children(args, endpoint, set(COMMANDS)))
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

    from common.fabric.readiness import StatusBoard
    from moirs.commands.up_story import UpConsole

    console = UpConsole(c.name for c in supervisor.children)
    from services.recorder.cache import RecentCache  # a restarted recorder catches up from it

    _cache = None if args.no_record else RecentCache(router, args.robot)
    from common.fabric.lifecycle import StatusReporter
    from common.fabric.service import Service

    with (
        router,
        Service(router, args.robot, "up", handle_signals=False) as own,
        StatusBoard(router, args.robot, on_change=console.on_change) as board,
    ):
        console.reporter = StatusReporter(own)  # "up": ready once every child is
        print(f"moirs up: Zenoh router on {endpoint} (robot {args.robot!r})", flush=True)
        if args.secure is not None:
            print(f"  secure: mTLS only, ACL on; certificates in {args.secure}", flush=True)
        print(f"  simulated arm: {args.sequence}", flush=True)
        print(f"  logs: {args.log_dir}/<service>.log", flush=True)
        if not args.no_record:
            print(
                f"  recording: {args.record} (after a recorder restart: "
                f"{part_path(args.record, 1).name}, ...)",
                flush=True,
            )
        print(f"  services: {', '.join(c.name for c in supervisor.children)}", flush=True)
        if args.view:
            print(
                f"  view: http://127.0.0.1:8080/ (if taken, the next free port: see "
                f"{args.log_dir}/view.log)",
                flush=True,
            )
        print("  Ctrl-C stops everything", flush=True)
        supervisor.start()
        console.attach(board)
        deadline = None if args.duration is None else time.monotonic() + args.duration
        try:
            while not stop.wait(0.2):
                for note in supervisor.poll():
                    print(f"moirs up: {note}", flush=True)
                console.tick()
                if deadline is not None and time.monotonic() >= deadline:
                    break
        finally:
            console.stopping = True
            lag = console.recorder_lag()
            print(f"moirs up: stopping{f' (recorder: {lag})' if lag else ''}", flush=True)
            _stop_all(supervisor, None if args.no_record else Path(args.record))
    if not args.no_record:
        _print_recordings(Path(args.record))
    print("moirs up: stopped", flush=True)
    if interrupted.is_set():
        # after the story of the stop: a Ctrl-C ends as it does for every command (cli.md)
        print("interrupted", file=sys.stderr, flush=True)
        from moirs.exits import ExitCode

        return ExitCode.INTERRUPTED
    return 0
