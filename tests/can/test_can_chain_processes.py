"""End to end across processes: ``moirs sim`` on the zenoh CAN interface, ``moirs discovery``
in another process, and this test as a plain Zenoh client of the sequence key.
"""

from __future__ import annotations

import json
import subprocess
import threading
from collections.abc import Iterator

import pytest
import zenoh

from common.fabric.messages import Ack, Message, Plug, Unplug
from common.fabric.service import command
from common.fabric.zenoh_conf import Router, start_router
from tests.conftest import MOIRS, run_moirs

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def router() -> Iterator[Router]:
    with start_router() as r:
        yield r


class Client:
    """Subscribes to the sequence key and keeps the latest sequence ('' after a delete)."""

    def __init__(self, router: Router, robot: str) -> None:
        self.robot = robot
        self.session = zenoh.open(router.client_config())
        self.latest: str | None = None
        self._cv = threading.Condition()
        self._sub = self.session.declare_subscriber(
            f"moirs/{robot}/discovery/sequence", self._on_sample
        )

    def _on_sample(self, sample: zenoh.Sample) -> None:
        with self._cv:
            if sample.kind == zenoh.SampleKind.DELETE:
                self.latest = ""
            else:
                self.latest = json.loads(sample.payload.to_bytes())["sequence"]
            self._cv.notify_all()

    def wait_for(self, sequence: str, timeout: float = 15.0) -> None:
        with self._cv:
            if not self._cv.wait_for(lambda: self.latest == sequence, timeout):
                raise AssertionError(f"expected {sequence!r}, latest is {self.latest!r}")

    def put(self, suffix: str, payload: object) -> None:
        self.session.put(f"moirs/{self.robot}/{suffix}", json.dumps(payload))

    def command(self, suffix: str, message: Message) -> Ack:
        """As a client that must not lose it: a query, whose answer proves the simulator got
        it (a put right after discovery's first sequence can beat the simulator's subscriber
        to the router, and vanish)."""
        return command(self.session, f"moirs/{self.robot}/{suffix}", message, timeout_s=10.0)

    def close(self) -> None:
        self._sub.undeclare()
        self.session.close()


def _spawn(router: Router, robot: str, *args: str) -> subprocess.Popen[bytes]:
    return subprocess.Popen(
        [
            *MOIRS,
            *args,
            "--robot",
            robot,
            "--connect",
            router.endpoint,
            "--log-level",
            "warning",
        ],
    )


def _stop(proc: subprocess.Popen[bytes]) -> int:
    proc.terminate()
    return proc.wait(timeout=10)


def test_processes_enumerate_plug_unplug_and_restart(router: Router) -> None:
    robot = "xproc"
    client = Client(router, robot)
    sim = _spawn(router, robot, "sim", "--sequence", "H1-H2(pivot=-45)-L3(pivot=90,port=45)")
    disc = _spawn(router, robot, "discovery")
    try:
        client.wait_for("H1-H2(pivot=-45)-L3(pivot=90,port=45)")
        assert client.command("sim/plug", Plug("L4(port=30)")).accepted
        client.wait_for("H1-H2(pivot=-45)-L3(pivot=90,port=45)-L4(port=30)", timeout=3)
        client.put("sim/plug", {"unit": "X9"})  # rejected and logged; the simulator goes on
        assert client.command("sim/unplug", Unplug(2)).accepted
        client.wait_for("H1", timeout=3)
        assert client.command("sim/plug", Plug("L1")).accepted
        client.wait_for("H1-L1", timeout=3)
        tokens = {
            str(r.ok.key_expr)
            for r in client.session.liveliness().get(f"moirs/{robot}/**")
            if r.ok is not None
        }
        assert {
            f"moirs/{robot}/modules/1",
            f"moirs/{robot}/modules/2",
            f"moirs/{robot}/alive/discovery",
            f"moirs/{robot}/alive/sim",
        } <= tokens
        assert f"moirs/{robot}/modules/3" not in tokens

        # restart discovery: the chain keeps its ids, the same sequence comes back
        assert _stop(disc) == 0
        client.latest = None
        disc = _spawn(router, robot, "discovery")
        client.wait_for("H1-L1")
        replies = list(client.session.get(f"moirs/{robot}/discovery/sequence"))
        first = replies[0].ok
        assert first is not None
        assert json.loads(first.payload.to_bytes())["modules"][1]["node_id"] == 2

        # restart the simulator, now dropping 2% of frames: discovery cuts, then re-enumerates
        assert _stop(sim) == 0
        client.wait_for("", timeout=5)
        sim = _spawn(
            router,
            robot,
            "sim",
            "--sequence",
            "H3-L4(port=-30)-L2",
            "--drop-rate",
            "0.02",
            "--seed",
            "7",
        )
        client.wait_for("H3-L4(port=-30)-L2")
    finally:
        for proc in (sim, disc):
            if proc.poll() is None:
                _stop(proc)
        client.close()


@pytest.mark.parametrize(
    "argv",
    [
        ["sim", "--drop-rate", "2"],
        ["sim", "--sequence", "H1-X2"],
        ["discovery", "--can-interface", "udp_multicast"],
    ],
)
def test_bad_arguments_exit_2_with_one_line(argv: list[str]) -> None:
    proc = run_moirs(*argv, timeout_s=30)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "error" in lines[0], proc.stderr
