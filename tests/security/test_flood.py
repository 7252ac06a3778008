"""Floods cannot starve the system (issue 14 item 4), as rows of the issue's table.

``moirs up --only sim,discovery,modelgen`` runs as a user runs it; a plain client floods
``sim/plug`` and ``sim/unplug`` with invalid commands at 10k/s for a bounded time. Discovery
must keep the chain (no module token goes away, the sequence does not change), modelgen must
keep the model (``model/info`` is never deleted), the simulator's log grows by a few lines,
and the simulator still obeys a good command afterwards.
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh

from common.fabric import keys
from moirs.harness import UpProcess
from tests.conftest import wait_for

pytestmark = pytest.mark.slow

#: the flood: rate (puts/s) and length (s); bench/bench_flood.py runs the issue's 10 s
RATE_HZ = 10_000
FLOOD_S = 3.0
#: invalid commands of every kind: off the chain, wrong type, not JSON, bad unit, non-finite,
#: too deep, oversize
INVALID = [
    (keys.sim_unplug(), json.dumps({"position": 99})),
    (keys.sim_unplug(), json.dumps({"position": "x"})),
    (keys.sim_unplug(), "not json"),
    (keys.sim_unplug(), '{"position": 1e400}'),
    (keys.sim_plug(), json.dumps({"unit": "Q9"})),
    (keys.sim_plug(), json.dumps({"unit": ""})),
    (keys.sim_plug(), "[" * 10_000 + "]" * 10_000),
    (keys.sim_plug(), json.dumps({"unit": "L" * 4000})),
]


@pytest.fixture(scope="module")
def system(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[UpProcess, Path]]:
    logs = tmp_path_factory.mktemp("flood")
    up = UpProcess(logs, only=("sim", "discovery", "modelgen"))
    try:
        up.wait_info(lambda i: i.get("dof") == 3, timeout_s=120)
        yield up, logs
    finally:
        up.stop()


def flood(session: zenoh.Session, rate_hz: float, duration_s: float) -> int:
    """Put the invalid commands round-robin at ``rate_hz`` for ``duration_s``; returns the count."""
    payloads = [(key, payload.encode()) for key, payload in INVALID]
    publishers = {key: session.declare_publisher(key) for key, _ in payloads}
    sent, start = 0, time.monotonic()
    try:
        while (now := time.monotonic() - start) < duration_s:
            due = int(now * rate_hz)
            while sent < due:
                key, data = payloads[sent % len(payloads)]
                publishers[key].put(data)
                sent += 1
            time.sleep(0.002)
    finally:
        for publisher in publishers.values():
            publisher.undeclare()
    return sent


class Watch:
    """What discovery and modelgen say while the flood runs: every change is a downtime."""

    def __init__(self, session: zenoh.Session) -> None:
        self.events: list[str] = []
        self._lock = threading.Lock()
        self._entities = [
            session.declare_subscriber(keys.discovery_sequence(), self._on_sequence),
            session.declare_subscriber(keys.model_info(), self._on_info),
            session.liveliness().declare_subscriber(keys.modules_all(), self._on_token),
        ]

    def _add(self, event: str) -> None:
        with self._lock:
            self.events.append(event)

    def _on_sequence(self, sample: zenoh.Sample) -> None:
        self._add(f"sequence {sample.kind}: {sample.payload.to_string()[:80]}")

    def _on_info(self, sample: zenoh.Sample) -> None:
        self._add(f"model/info {sample.kind}")

    def _on_token(self, sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.DELETE:
            self._add(f"module token gone: {sample.key_expr}")

    def close(self) -> None:
        for entity in self._entities:
            entity.undeclare()


def test_a_flood_of_invalid_plug_and_unplug_costs_no_downtime(
    system: tuple[UpProcess, Path],
) -> None:
    up, logs = system
    before = up.wait_info(lambda i: i.get("dof") == 3)
    sim_log = logs / "sim.log"
    size_before = sim_log.stat().st_size
    watch = Watch(up.session)
    try:
        sent = flood(up.session, RATE_HZ, FLOOD_S)
        time.sleep(1.5)  # longer than discovery's loss detection (3 heartbeat periods)
    finally:
        watch.close()
    assert sent >= 0.9 * RATE_HZ * FLOOD_S
    assert watch.events == [], f"downtime during the flood: {watch.events[:5]}"
    after = up.wait_info(lambda i: i.get("dof") == 3, timeout_s=5)
    assert after["model_id"] == before["model_id"]
    growth = sim_log.stat().st_size - size_before
    # at most one line per key per second, each cut to a few hundred characters
    assert growth <= 10_000, f"sim.log grew {growth} bytes for {sent} rejected commands"
    new = sim_log.read_bytes()[size_before:].decode(errors="replace")
    assert "sim/unplug" in new and "sim/plug" in new and "more rejected on this key" in new
    # and the simulator still obeys: a good plug, acknowledged, gives a 4-DoF model
    ack = up.plug("L1", timeout_s=30)
    up.wait_info(lambda i: i.get("model_id") == ack.details["model_id"], timeout_s=60)


def test_a_5_mb_unit_string_is_one_short_log_line(system: tuple[UpProcess, Path]) -> None:
    up, logs = system
    sim_log = logs / "sim.log"
    time.sleep(1.1)  # past the rate limit of the previous rejection on this key
    size_before = sim_log.stat().st_size
    up.session.put(keys.sim_plug(), json.dumps({"unit": "L" * 5_000_000}))

    def logged() -> bool:
        return "sim/plug" in sim_log.read_bytes()[size_before:].decode(errors="replace")

    wait_for(logged, timeout_s=20, what="the rejection in sim.log")
    new = sim_log.read_bytes()[size_before:].decode(errors="replace").splitlines()
    assert max(len(line) for line in new) < 1000, [line[:200] for line in new]
    assert any("over the limit of 1024 bytes" in line for line in new), new
