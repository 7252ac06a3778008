"""Power-ups of random arms under load, against discovery as a process (issue 21 item 3).

Shared by ``tests/can/test_can_chain_powerups.py`` (a seeded few) and ``bench/bench_discovery.py``
(200, with figures). The parts are real: a Zenoh router, ``moirs discovery`` as a process on the
``zenoh`` CAN interface, and a :class:`~simulator.SimChain` in this process on its own Zenoh
session (so across processes, as in ``moirs up``). Each power-up puts a fresh random valid arm
on the bus, waits for discovery to publish it, then powers it off and waits for the empty chain.

A published sequence is *wrong* when it is not a prefix of the arm its modules belong to
(each power-up's serials are its own), module for module and serial for serial: a prefix is a
chain discovery has not finished, a skip or a mix-up is a chain that is not there. A late
sequence of the previous arm, published after the next one powered up, is judged against
the arm it names.
"""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
import threading
import time
from pathlib import Path

import can
import numpy as np
import zenoh

from common.fabric import keys
from common.fabric.closing import Closing
from common.fabric.zenoh_conf import Router, start_router
from common.model.assembly import random_sequence
from common.model.sequence import Sequence, format_sequence
from simulator import SimChain

__all__ = ["PowerUp", "PowerUpRig", "Spinners", "summarize"]

MOIRS = [sys.executable, "-m", "moirs"]
SPIN = "while True: pass"
LOG = ("--log-level", "info")


class Spinners(Closing):
    """``count`` processes that each spin a core, as a busy machine's other work does."""

    def __init__(self, count: int) -> None:
        self.procs = [subprocess.Popen([sys.executable, "-c", SPIN]) for _ in range(count)]

    def close(self) -> None:
        for proc in self.procs:
            if proc.poll() is None:
                proc.kill()
            proc.wait(timeout=10)


@dataclasses.dataclass
class PowerUp:
    """One power-up: the arm, and what discovery published until the empty chain after it."""

    arm: str
    serials: tuple[str, ...]
    powered_s: float
    published: list[tuple[float, str, tuple[str, ...]]] = dataclasses.field(default_factory=list)
    full_s: float | None = None

    #: every arm powered so far, by the serial of its first module
    arms: dict[str, tuple[str, tuple[str, ...]]] = dataclasses.field(default_factory=dict)

    @property
    def wrong(self) -> list[str]:
        """Published chains that are not a prefix of the arm they name (serials included)."""
        out = []
        for _, text, serials in self.published:
            if not serials:
                continue
            arm, arm_serials = self.arms.get(serials[0], (self.arm, self.serials))
            got, units = text.split("-"), arm.split("-")
            if got != units[: len(got)] or serials != arm_serials[: len(serials)]:
                out.append(f"{text} serials {list(serials)} (arm {arm})")
        return out

    @property
    def first_s(self) -> float | None:
        """Seconds from power-up to the first non-empty sequence."""
        firsts = [t for t, text, _ in self.published if text]
        return firsts[0] - self.powered_s if firsts else None

    @property
    def full_after_first_s(self) -> float | None:
        first = self.first_s
        if first is None or self.full_s is None:
            return None
        return self.full_s - self.powered_s - first


class _Watch:
    """The sequences published on the key, as (time, sequence or '', serials)."""

    def __init__(self, session: zenoh.Session, robot: str) -> None:
        self.events: list[tuple[float, str, tuple[str, ...]]] = []
        self._cv = threading.Condition()
        self._sub = session.declare_subscriber(keys.discovery_sequence(robot), self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        now = time.monotonic()
        if sample.kind == zenoh.SampleKind.DELETE or not sample.payload.to_bytes():
            event = (now, "", ())
        else:
            body = json.loads(sample.payload.to_bytes())
            serials = tuple(m["serial"] for m in body.get("modules", []))
            event = (now, body.get("sequence") or "", serials)
        with self._cv:
            self.events.append(event)
            self._cv.notify_all()

    def wait(self, since: int, predicate: object, timeout_s: float) -> bool:
        """Wait until an event from index ``since`` on satisfies ``predicate(text, serials)``."""
        assert callable(predicate)
        deadline = time.monotonic() + timeout_s
        with self._cv:
            while True:
                if any(predicate(e[1], e[2]) for e in self.events[since:]):
                    return True
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cv.wait(left)

    def close(self) -> None:
        self._sub.undeclare()


class PowerUpRig(Closing):
    """A router, ``moirs discovery`` as a process, and a bus to power simulated arms on."""

    def __init__(
        self,
        robot: str = "powerups",
        port: int | None = None,
        log: Path | None = None,
        *,
        env: dict[str, str] | None = None,
    ):
        self.robot = robot
        self.router: Router = start_router(port)
        self.session = zenoh.open(self.router.client_config())
        self.watch = _Watch(self.session, robot)
        self._log = open(log, "wb") if log is not None else subprocess.DEVNULL  # noqa: SIM115
        self.discovery = subprocess.Popen(
            [*MOIRS, "discovery", "--robot", robot, "--connect", self.router.endpoint, *LOG],
            stdout=self._log,
            stderr=self._log,
            env=env,
        )
        # The simulated arms live in a process of their own, with the twin's dynamics, as in
        # ``moirs sim``; this process only watches.
        self.sim = subprocess.Popen(
            [sys.executable, "-m", "tests.discovery_rig", self.router.endpoint, robot],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=self._log,
            text=True,
            cwd=Path(__file__).resolve().parents[1],
            env=env,
        )
        self.count = 0
        self.arms: dict[str, tuple[str, tuple[str, ...]]] = {}
        # Discovery is up when its queryable answers (with an error: no chain yet).
        deadline = time.monotonic() + 60
        while not list(self.session.get(keys.discovery_sequence(robot), timeout=1.0)):
            if time.monotonic() > deadline or self.discovery.poll() is not None:
                raise RuntimeError("moirs discovery did not come up within 60 s")
            time.sleep(0.1)

    def power_up(self, arm: Sequence, *, full_timeout_s: float = 5.0) -> PowerUp:
        """Power ``arm`` up, wait for it (or the timeout), power it off, wait for empty."""
        self.count += 1
        text = format_sequence(arm)
        since = len(self.watch.events)
        serials = tuple(self._ask(f"up {text} {0x00100000 * self.count + 1}").split())
        self.arms[serials[0]] = (text, serials)
        result = PowerUp(text, serials, time.monotonic(), arms=self.arms)
        try:
            if self.watch.wait(since, lambda t, s: t == text and s == serials, full_timeout_s):
                result.full_s = next(
                    e[0] for e in self.watch.events[since:] if e[1] == text and e[2] == serials
                )
        finally:
            self._ask("off")
        self.watch.wait(since, lambda t, s: t == "", 5.0)
        result.published = list(self.watch.events[since:])
        return result

    def _ask(self, line: str) -> str:
        assert self.sim.stdin is not None and self.sim.stdout is not None
        self.sim.stdin.write(line + "\n")
        self.sim.stdin.flush()
        answer = self.sim.stdout.readline()
        if not answer:
            raise RuntimeError(f"the simulator process exited (status {self.sim.poll()})")
        return answer.strip()

    def close(self) -> None:
        if self.discovery.poll() is None:
            self.discovery.terminate()
            try:
                self.discovery.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.discovery.kill()
                self.discovery.wait(timeout=10)
        if self.sim.poll() is None:
            assert self.sim.stdin is not None
            self.sim.stdin.close()
            try:
                self.sim.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.sim.kill()
                self.sim.wait(timeout=10)
        if self._log is not subprocess.DEVNULL:
            self._log.close()
        self.watch.close()
        self.session.close()
        self.router.close()


def random_arms(seed: int, count: int) -> list[Sequence]:
    """``count`` random valid arms of 2-6 modules (the assembly rules, grid twists)."""
    rng = np.random.default_rng(seed)
    return [random_sequence(rng, (2, 6)) for _ in range(count)]


def summarize(results: list[PowerUp]) -> dict[str, object]:
    """Counts and times of a run of power-ups."""
    wrong = [(r.arm, w) for r in results for w in r.wrong]
    late = [r.arm for r in results if r.full_s is None]
    after = [r.full_after_first_s for r in results if r.full_after_first_s is not None]
    firsts = [r.first_s for r in results if r.first_s is not None]
    return {
        "power_ups": len(results),
        "wrong": wrong,
        "never_full": late,
        "full_over_2s_after_first": [
            r.arm for r in results if r.full_after_first_s is not None and r.full_after_first_s > 2
        ],
        "first_median_s": float(np.median(firsts)) if firsts else None,
        "first_max_s": max(firsts) if firsts else None,
        "full_after_first_max_s": max(after) if after else None,
        "partial_first": sum(1 for r in results if r.full_after_first_s not in (None, 0.0)),
    }


def _serve(endpoint: str, robot: str) -> None:
    """The simulator side: ``up ARM SERIAL_BASE`` powers an arm up (prints its serials),
    ``off`` powers it off (prints ``ok``); one line each on stdin and stdout."""
    from simulator.twin import ArmTwin

    bus = can.Bus(interface="zenoh", channel=keys.can(robot), zenoh_connect=endpoint)
    with ArmTwin() as twin:
        chain: SimChain | None = None
        for line in sys.stdin:
            command, *args = line.split()
            if command == "up":
                chain = SimChain(
                    bus,
                    args[0],
                    owns_bus=False,
                    serial_base=int(args[1]),
                    drive_factory=twin.drive_factory,
                )
                twin.bind(chain)
                chain.start()
                print(" ".join(m.identity.serial for m in chain.modules), flush=True)
            elif command == "off" and chain is not None:
                chain.close()
                print("ok", flush=True)
    bus.shutdown()


if __name__ == "__main__":
    _serve(*sys.argv[1:3])
