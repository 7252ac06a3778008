"""The loss check without numpy gives what the numpy rule gave, on the same frames.

``LossWatch`` became plain lists (issue 22: a numpy call on six elements, per cycle and per
TPDO, cost more than the loop). It is safety logic, so it is held to the rule it replaced:
:class:`_NumpyRule` below is that rule as it was (9b343ee), vectorised. Both see the same
random streams of TPDOs, heartbeats, SYNCs and checks, on a clock the test owns, and must
name the same nodes with the same reasons at every check. The streams are built to reach
every branch: one node falling silent, a whole chain silent, late heartbeats with TPDOs still
coming, nodes not expected, timeouts shorter and longer than 2.5 cycles.
"""

from __future__ import annotations

import random
import time

import numpy as np
import pytest

from services.actuator_bus.watchdog import (
    ALL_SILENT_S,
    ALL_SILENT_SYNCS,
    HEARTBEAT_TIMEOUT_FACTOR,
    MISSED_SYNCS,
    LossWatch,
)


class _NumpyRule:
    """The numpy loss rule before the rewrite, kept as the reference."""

    def __init__(self, n: int, heartbeat_period_ns: int) -> None:
        now = time.time()
        self.heartbeat_period_ns = np.full(n, heartbeat_period_ns, dtype=np.int64)
        self.hb_ts, self.pdo_ts = np.full(n, now), np.full(n, now)
        self.newest_hb = self.newest_pdo = now
        self.answers = np.zeros(n, dtype=np.int64)
        self.answers_at = np.zeros((n, n), dtype=np.int64)
        self.any_rx_ns, self.syncs = time.monotonic_ns(), 0

    def on_sync(self) -> None:
        self.syncs += 1

    def on_tpdo(self, j: int, ts: float, answers_sync: bool) -> None:
        self.pdo_ts[j] = ts
        self.newest_pdo = max(self.newest_pdo, ts)
        if answers_sync:
            self.answers[j] += 1
            self.answers_at[j] = self.answers
        self.any_rx_ns, self.syncs = time.monotonic_ns(), 0

    def on_heartbeat(self, j: int, ts: float) -> None:
        self.hb_ts[j] = ts
        self.newest_hb = max(self.newest_hb, ts)
        self.any_rx_ns, self.syncs = time.monotonic_ns(), 0

    def lost(
        self, now_ns: int, expected: np.ndarray, timeout_ns: int, cycle_ns: int
    ) -> list[tuple[int, str]]:
        if not len(expected):
            return []
        silent_hb = np.round((self.newest_hb - self.hb_ts) * 1e9)
        silent_pdo = np.round((self.newest_pdo - self.pdo_ts) * 1e9)
        behind = (self.answers[None, :] - self.answers_at).max(axis=1)
        limit = self.heartbeat_period_ns * HEARTBEAT_TIMEOUT_FACTOR
        quiet = (silent_pdo > max(2.5 * cycle_ns, timeout_ns / 2)) & (behind >= MISSED_SYNCS // 2)
        gone = (silent_pdo > timeout_ns) & (behind >= MISSED_SYNCS)
        lost = ((silent_hb > limit) & quiet | gone) & expected
        all_silent_ns = now_ns - self.any_rx_ns
        if (
            all_silent_ns > max(ALL_SILENT_S * 1e9, 3 * timeout_ns)
            and self.syncs > ALL_SILENT_SYNCS
        ):
            return [
                (
                    int(j),
                    f"lost: no frame from any module for {all_silent_ns / 1e6:.0f} ms and "
                    f"{self.syncs} SYNCs",
                )
                for j in np.flatnonzero(expected)
            ]
        if lost.any():
            lost |= quiet & expected
        return [
            (
                int(j),
                f"lost: no TPDO for {silent_pdo[j] / 1e6:.0f} ms and {behind[j]} SYNCs, no "
                f"heartbeat for {silent_hb[j] / 1e6:.0f} ms (period "
                f"{self.heartbeat_period_ns[j] / 1e6:.0f} ms), while the other modules' came",
            )
            for j in np.flatnonzero(lost)
        ]


class _Clock:
    """``time.time`` and ``time.monotonic_ns`` that move only when the test says."""

    def __init__(self) -> None:
        self.ns = 1_766_000_000 * 10**9

    def time(self) -> float:
        return self.ns / 1e9

    def monotonic_ns(self) -> int:
        return self.ns


def _run(seed: int, clock: _Clock) -> tuple[int, int, int]:
    """One random stream into both; returns (checks, checks that found a loss, losses)."""
    rng = random.Random(seed)
    n = rng.randint(1, 8)
    period_ns = rng.choice([20, 50, 100, 250]) * 1_000_000
    cycle_ns = rng.choice([2_000_000, 4_000_000, 10_000_000])
    timeout_ns = rng.choice([5, 10, 20, 30, 50, 100]) * 1_000_000
    new, ref = LossWatch(n, period_ns), _NumpyRule(n, period_ns)
    if rng.random() < 0.5:  # periods as the drives' SDO reads set them
        for j in range(n):
            new.heartbeat_period_ns[j] = ref.heartbeat_period_ns[j] = rng.choice([20, 100]) * 10**6
    expected = [rng.random() < 0.9 for _ in range(n)]
    silent = set(rng.sample(range(n), rng.randint(0, n)))  # nodes that may fall quiet
    deaf_hb = rng.random() < 0.3  # heartbeats late while TPDOs come (a starved timer)
    chain_gone_at = rng.randint(30, 400) if rng.random() < 0.2 else None
    starved = rng.random() < 0.5  # few SYNCs sent once the chain is gone: long cycles
    checks = found = losses = 0
    for cycle in range(rng.randint(50, 400)):
        chain_gone = chain_gone_at is not None and cycle >= chain_gone_at
        step_ns = cycle_ns * (rng.randint(5, 12) if chain_gone and starved else 1)
        clock.ns += step_ns + rng.randint(-cycle_ns // 4, cycle_ns // 4)
        new.on_sync()
        ref.on_sync()
        for j in range(n):
            if chain_gone or (j in silent and cycle > 20 and rng.random() < 0.97):
                continue
            rx = clock.ns / 1e9 + rng.uniform(0, cycle_ns / 1e9)  # receive timestamps jitter
            for answers in (True, False) if rng.random() < 0.9 else (True,):
                new.on_tpdo(j, rx, answers)
                ref.on_tpdo(j, rx, answers)
            if (cycle * cycle_ns) % period_ns < cycle_ns and not (deaf_hb and j in silent):
                new.on_heartbeat(j, rx)
                ref.on_heartbeat(j, rx)
        if rng.random() < 0.02:  # the drives' restart: everyone heard from just now
            new.restart()
            periods, ref = ref.heartbeat_period_ns, _NumpyRule(n, 0)
            ref.heartbeat_period_ns = periods
        if rng.random() < 0.7:
            checks += 1
            got = new.lost(clock.ns, expected, timeout_ns, cycle_ns)
            want = ref.lost(clock.ns, np.array(expected, dtype=bool), timeout_ns, cycle_ns)
            assert got == want, (seed, cycle)
            found += bool(want)
            losses += len(want)
    return checks, found, losses


def test_the_list_watch_finds_what_the_numpy_rule_found(monkeypatch: pytest.MonkeyPatch) -> None:
    clock = _Clock()
    monkeypatch.setattr(time, "time", clock.time)
    monkeypatch.setattr(time, "monotonic_ns", clock.monotonic_ns)
    checks = found = losses = 0
    for seed in range(400):
        c, f, lost = _run(seed, clock)
        checks, found, losses = checks + c, found + f, losses + lost
    # the streams reach losses often, and quiet checks far more often
    assert checks > 30_000 and 2_000 < found < checks // 2 and losses > found, (
        checks,
        found,
        losses,
    )


def test_no_expected_node_is_never_lost() -> None:
    watch = LossWatch(3, 100_000_000)
    assert watch.lost(time.monotonic_ns() + 10**12, [], 10_000_000, 10_000_000) == []
    assert watch.lost(time.monotonic_ns() + 10**12, [False] * 3, 10_000_000, 10_000_000) == []
