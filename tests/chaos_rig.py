"""Chaos against a whole ``moirs up`` (issue 21 item 6): random events, invariants checked all along.

A seeded random valid arm runs under ``moirs up`` (with the recorder) beside spinning
processes; every 1-4 s one event: plug, unplug, plug-then-unplug within 0.2 s, SIGKILL of a
random child of ``moirs up``, a flood of junk puts on command keys, or a plan with
``execute: true``. Checked all along, each violation kept with its time:

- ``sequence``: the published sequence differs from the simulated chain for more than 1 s;
- ``limits``: a joint state beyond the catalogue's position or velocity limit;
- ``ready``: not every service ready on the chain's model 3 s after the last event (checked
  only when the next event is later than that);
- ``recording``: a gap of more than 0.5 s in the recorded joint states around a recorder kill;
- ``trajectory``: a plan executed (accepted by the bus) for a model that is not the chain's.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import os
import random
import signal
import threading
import time
from pathlib import Path

import numpy as np
import zenoh

from common.fabric import keys
from common.fabric.messages import Goal, JointState, PlanRequest, Trajectory
from common.fabric.service import request
from common.model.assembly import random_sequence
from common.model.catalogue import default_catalogue
from common.model.sequence import Sequence, format_sequence, model_id, parse_sequence
from services.recorder.files import run_files
from services.recorder.replay import iter_recording
from tests.discovery_rig import Spinners

__all__ = ["ChaosReport", "run_chaos"]

SEQUENCE_GRACE_S = 1.0
READY_AFTER_S = 3.0
RECORDING_GAP_S = 0.5
PLUGGABLE = ("L1", "L2", "L3(port=90)", "H1", "H2(pivot=45)")
JUNK_KEYS = ("sim/plug", "sim/unplug", "bus/trajectory", "bus/stop", "scene", "model/info")


@dataclasses.dataclass
class ChaosReport:
    seed: int
    events: list[tuple[float, str]] = dataclasses.field(default_factory=list)
    violations: list[tuple[float, str, str]] = dataclasses.field(default_factory=list)
    checks: dict[str, int] = dataclasses.field(default_factory=dict)

    def violate(self, t0: float, kind: str, what: str) -> None:
        self.violations.append((round(time.monotonic() - t0, 2), kind, what))

    def count(self, kind: str) -> None:
        self.checks[kind] = self.checks.get(kind, 0) + 1


class _Truth:
    """The simulated chain as the chaos changed it, and what discovery published."""

    def __init__(self, arm: str) -> None:
        # one token per module: split by the parser (a "-" also signs a negative parameter)
        self.units = [format_sequence(Sequence((u,))) for u in parse_sequence(arm).units]
        self.changed = time.monotonic()
        self.published = ""
        self.lock = threading.Lock()

    @property
    def text(self) -> str:
        return "-".join(self.units)


def _children(pid: int, *, spares: bool = False) -> list[tuple[int, str]]:
    """(pid, moirs command) of the direct children of ``pid``: its services, or (``spares``)
    the warm spares waiting for a turn, whose stdin is still the supervisor's pipe."""
    out = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            stat = Path(f"/proc/{entry}/stat").read_text()
            argv = Path(f"/proc/{entry}/cmdline").read_bytes().split(b"\0")
            waiting = os.readlink(f"/proc/{entry}/fd/0").startswith("pipe:")
        except OSError:
            continue
        if int(stat.rsplit(")", 1)[1].split()[1]) != pid or waiting != spares:
            continue
        words = [w.decode(errors="replace") for w in argv]
        name = words[words.index("moirs") + 1] if "moirs" in words[:-1] else "?"
        out.append((int(entry), name))
    return out


def run_chaos(seed: int, seconds: float, log_dir: Path, spinners: int = 2) -> ChaosReport:
    from moirs.harness import UpProcess

    rng = random.Random(seed)
    arm = format_sequence(random_sequence(np.random.default_rng(seed), (2, 4)))
    report = ChaosReport(seed)
    truth = _Truth(arm)
    record = log_dir / "chaos.mcap"
    limits = {k: a.position_limit_rad for k, a in default_catalogue().actuators.items()}
    speeds = {k: a.velocity_limit_rad_s for k, a in default_catalogue().actuators.items()}
    kills: list[float] = []  # wall-clock s of recorder kills
    with Spinners(spinners), UpProcess(log_dir, record=record, extra=["--sequence", arm]) as up:
        up.wait_ready(timeout_s=180)
        t0 = time.monotonic()
        session: zenoh.Session = up.session

        def on_sequence(sample: zenoh.Sample) -> None:
            text = ""
            if sample.kind == zenoh.SampleKind.PUT:
                text = json.loads(sample.payload.to_bytes()).get("sequence", "")
            with truth.lock:
                truth.published = text

        def on_state(sample: zenoh.Sample) -> None:
            try:
                state = JointState.from_json(sample.payload.to_bytes())
            except Exception:
                return  # junk is the flood's business, not an invariant
            with truth.lock:
                kinds = [u[0] for u in truth.units]
            report.count("limits")
            velocity = state.velocity or ()
            for name, q, v in zip(state.name, state.position, velocity, strict=False):
                # by name: a bus that lost a joint leaves it out, and the rest shift
                i = int(name.rsplit("_", 1)[1]) - 1 if name.startswith("joint_") else -1
                kind = kinds[i] if 0 <= i < len(kinds) else "L"
                if abs(q) > limits[kind] + 1e-3 or abs(v) > 1.05 * speeds[kind]:
                    report.violate(t0, "limits", f"joint {i + 1} q={q:.3f} v={v:.3f} ({kind})")

        subs = [
            session.declare_subscriber(keys.discovery_sequence(), on_sequence),
            session.declare_subscriber(keys.bus_joint_states(), on_state),
        ]
        # what discovery published before this subscriber was there: a subscriber gets only
        # what is put after it, and a checker that starts from "" calls discovery wrong
        for reply in session.get(keys.discovery_sequence(), timeout=10.0):
            if reply.ok is not None:
                on_sequence(reply.ok)
        stop = threading.Event()

        def watch_sequence() -> None:
            wrong_since: float | None = None
            while not stop.wait(0.05):
                with truth.lock:
                    same, text, pub = truth.published == truth.text, truth.text, truth.published
                report.count("sequence")
                now = time.monotonic()
                if same:
                    wrong_since = None
                elif wrong_since is None:
                    wrong_since = max(now, truth.changed)
                elif now - wrong_since > SEQUENCE_GRACE_S:
                    report.violate(t0, "sequence", f"published {pub!r} for chain {text!r}")
                    wrong_since = now  # one violation per second of it

        watcher = threading.Thread(target=watch_sequence, daemon=True)
        watcher.start()
        deadline = t0 + seconds
        while time.monotonic() < deadline:
            event = rng.choice(("plug", "unplug", "blink", "kill", "junk", "plan", "plan"))
            _apply(event, rng, up, truth, report, t0, kills)
            gap_s = rng.uniform(1.0, 4.0)
            if gap_s > READY_AFTER_S:
                time.sleep(READY_AFTER_S)
                _check_ready(up, truth, report, t0)
                time.sleep(gap_s - READY_AFTER_S)
            else:
                time.sleep(gap_s)
        stop.set()
        watcher.join(2)
        for sub in subs:
            sub.undeclare()
        status, output = up.stop()
        if status != 130:  # Ctrl-C, as UpProcess.stop sends it: 130 after a clean stop
            report.violate(t0, "stop", f"moirs up exited {status}: {output[-500:]}")
    _check_recording(record, kills, report)
    return report


def _apply(
    event: str,
    rng: random.Random,
    up: object,
    truth: _Truth,
    report: ChaosReport,
    t0: float,
    kills: list[float],
) -> None:
    from moirs.harness import CommandRefused, UpProcess

    assert isinstance(up, UpProcess)
    report.events.append((round(time.monotonic() - t0, 2), event))
    try:
        if event == "plug" and len(truth.units) < 6:
            unit = rng.choice(PLUGGABLE)
            up.plug(unit)
            with truth.lock:
                truth.units.append(unit)
                truth.changed = time.monotonic()
        elif event == "unplug" and len(truth.units) > 2:
            position = rng.randint(3, len(truth.units))
            up.unplug(position)
            with truth.lock:
                del truth.units[position - 1 :]
                truth.changed = time.monotonic()
        elif event == "blink" and len(truth.units) < 6:
            up.plug(rng.choice(PLUGGABLE))
            time.sleep(rng.uniform(0.0, 0.2))
            up.unplug(len(truth.units) + 1)
            with truth.lock:
                truth.changed = time.monotonic()
        elif event == "kill":
            children = [c for c in _children(up.process.pid) if c[1] != "sim"]
            if children:
                pid, name = rng.choice(children)
                report.events[-1] = (report.events[-1][0], f"kill {name}")
                os.kill(pid, signal.SIGKILL)
                if name == "record":
                    kills.append(time.time())
        elif event == "junk":
            for _ in range(300):
                key = f"moirs/{up.robot}/{rng.choice(JUNK_KEYS)}"
                up.session.put(key, os.urandom(rng.randint(0, 64)))
        elif event == "plan":
            _plan(rng, up, truth, report, t0)
    except CommandRefused as exc:
        report.events[-1] = (report.events[-1][0], f"{event} refused: {exc}")
    except Exception as exc:  # the chaos goes on; the invariants judge the system
        report.events[-1] = (report.events[-1][0], f"{event} failed: {exc}")


def _plan(rng: random.Random, up: object, truth: _Truth, report: ChaosReport, t0: float) -> None:
    from moirs.harness import UpProcess

    assert isinstance(up, UpProcess)
    with truth.lock:
        n, chain = len(truth.units), truth.text
    goal = Goal(joints=tuple(rng.uniform(-0.4, 0.4) for _ in range(n)))
    reply = request(
        up.session,
        keys.planner_plan(up.robot),
        Trajectory,
        PlanRequest(goal=goal, execute=True),
        timeout_s=15,
    )
    executed = (reply.stats or {}).get("bus", {}) if hasattr(reply, "stats") else {}
    with truth.lock:
        now_chain, changed = truth.text, truth.changed
    report.count("trajectory")
    accepted = bool(executed.get("accepted")) if isinstance(executed, dict) else False
    stable = now_chain == chain and time.monotonic() - changed > SEQUENCE_GRACE_S
    if accepted and stable and reply.model_id != model_id(parse_sequence(chain)):
        report.violate(t0, "trajectory", f"accepted on {reply.model_id} for chain {chain}")


def _check_ready(up: object, truth: _Truth, report: ChaosReport, t0: float) -> None:
    from moirs.commands.up_story import SILENT_S
    from moirs.harness import UpProcess

    assert isinstance(up, UpProcess)
    with truth.lock:
        expected = model_id(parse_sequence(truth.text))
    report.count("ready")
    current = up.board.ready_on(up.services, silent_s=SILENT_S)
    if current != expected:
        statuses = {
            n: f"{s.state} {s.model_id == expected} {s.reason[:60]}"
            for n, s in up.board.statuses().items()
        }
        report.violate(t0, "ready", f"not ready on {expected}: {statuses}")


def _check_recording(record: Path, kills: list[float], report: ChaosReport) -> None:
    stamps: list[float] = []
    for part in run_files(record):
        for channel, message in iter_recording(part):
            if channel.topic == keys.bus_joint_states():
                stamps.append(message.publish_time / 1e9)
    stamps.sort()
    for kill in kills:
        report.count("recording")
        around = [s for s in stamps if kill - 1.0 <= s <= kill + 3.0]
        gaps = [b - a for a, b in itertools.pairwise(around)]
        worst = max(gaps, default=4.0)
        if worst > RECORDING_GAP_S:
            report.violations.append((kill, "recording", f"gap of {worst:.2f} s at a kill"))
