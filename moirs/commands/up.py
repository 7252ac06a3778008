"""``moirs up``: the whole system on one machine.

An embedded Zenoh router, the simulated chain, every service as its own process under a
supervisor that restarts a crashed one, and the MCAP recorder. Ctrl-C (or SIGTERM) stops
the children in reverse start order, the recorder last so that the file holds everything,
and leaves a valid MCAP and no orphans.

Each child is ``python -m moirs <command> --robot R --connect <router>``; its output goes
to ``<log-dir>/<command>.log``. With ``--secure DIR`` (docs/security.md) the router speaks
mTLS only, with the generated ACL, and each child gets ``--config DIR/ROLE.json5``. A
restarted recorder continues in ``NAME.1.mcap`` and so on; every file is printed at the end.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from types import FrameType
from typing import IO

from common.fabric.cli_types import number
from common.fabric.keys import DEFAULT_ROBOT

__all__ = ["DEFAULT_SEQUENCE", "Child", "Supervisor", "add_arguments", "run"]

#: paper section 5.2: the 3-DoF vertical-farm cell arm
DEFAULT_SEQUENCE = "H1-L3(pivot=90,port=45)-L1"
DEFAULT_LISTEN = "tcp/127.0.0.1:7447"
#: start order; a command that is not installed in COMMANDS is left out
SERVICES = ("sim", "discovery", "modelgen", "planner", "actuator-bus")
#: the certificate (role) of a child in --secure mode, where it is not the child's name
ROLE_OF = {"record": "recorder", "view": "viewer", "foxglove": "viewer", "ros2": "operator"}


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
        )

    def stop(self, timeout_s: float) -> None:
        proc = self.process
        if proc is None:
            return
        if proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGTERM)
            try:
                proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(proc.pid, signal.SIGKILL)  # grandchildren left behind, if any
        if self._log is not None:
            self._log.close()


class Supervisor:
    """Starts children in order, restarts crashed ones with back-off, stops them in reverse."""

    BACKOFF_S = (0.5, 1.0, 2.0, 5.0)
    #: a child that ran this long since its last start is healthy: its back-off starts over
    HEALTHY_S = 30.0
    STOP_TIMEOUT_S = 8.0

    def __init__(self, children: list[Child]) -> None:
        self.children = children
        self.stopping = threading.Event()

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

    def stop(self) -> None:
        self.stopping.set()
        for child in reversed(self.children):
            child.stop(self.STOP_TIMEOUT_S)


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


def run(args: argparse.Namespace) -> int:
    import zenoh

    from common.fabric import keys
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

    def on_signal(signum: int, _frame: FrameType | None) -> None:
        stop.set()

    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, on_signal)

    last_model: list[str] = [""]

    def on_info(sample: zenoh.Sample) -> None:
        try:
            info = json.loads(sample.payload.to_bytes())
            model_id = str(info.get("model_id", "?"))
        except (ValueError, AttributeError):
            return
        if model_id != last_model[0]:
            last_model[0] = model_id
            print(
                f"model ready: {info.get('sequence', '?')}  model id {model_id}  "
                f"({info.get('dof', '?')} DoF)",
                flush=True,
            )

    with router:
        router.declare_subscriber(keys.model_info(args.robot), on_info)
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
        deadline = None if args.duration is None else time.monotonic() + args.duration
        try:
            while not stop.wait(0.2):
                for note in supervisor.poll():
                    print(f"moirs up: {note}", flush=True)
                if deadline is not None and time.monotonic() >= deadline:
                    break
        finally:
            print("moirs up: stopping", flush=True)
            supervisor.stop()
    if not args.no_record:
        _print_recordings(Path(args.record))
    print("moirs up: stopped", flush=True)
    return 0
