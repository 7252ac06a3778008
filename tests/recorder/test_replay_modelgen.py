"""Replay a real recording into a fresh network where only modelgen runs.

``tests/fixtures/plug_run.mcap`` was recorded from ``moirs up`` (simulator, discovery,
modelgen) while a module was plugged and unplugged (``tests/fixtures/record_fixture.py``).
Only its discovery sequences are replayed here; the models modelgen builds from them must
be the ones recorded, byte for byte, in the same order.
"""

from __future__ import annotations

import json
import subprocess
import threading
import time
from pathlib import Path

import pytest
from mcap.reader import make_reader

from common.fabric import keys
from services.recorder.replay import replay
from tests.conftest import MOIRS

FIXTURE = Path(__file__).parents[1] / "fixtures" / "plug_run.mcap"


def _recorded(topic: str) -> list[bytes]:
    with FIXTURE.open("rb") as f:
        return [bytes(m.data) for _, ch, m in make_reader(f).iter_messages() if ch.topic == topic]


@pytest.fixture
def modelgen(zenoh_router, subprocess_env):  # type: ignore[no-untyped-def]
    proc = subprocess.Popen(
        [
            *MOIRS,
            "modelgen",
            "--connect",
            zenoh_router.endpoint,
            "--robot",
            "arm",
        ],
        env=subprocess_env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    yield proc
    proc.terminate()
    proc.wait(20)


def test_replayed_sequences_rebuild_the_recorded_models(zenoh_session, modelgen) -> None:  # type: ignore[no-untyped-def]
    recorded_infos = [json.loads(d) for d in _recorded(keys.model_info())]
    recorded_urdfs = _recorded(keys.model_urdf())
    assert [i["dof"] for i in recorded_infos] == [3, 4, 3]

    session = zenoh_session()
    infos: list[dict] = []
    urdfs: list[bytes] = []
    lock = threading.Lock()

    def on_info(sample) -> None:  # type: ignore[no-untyped-def]
        with lock:
            infos.append(json.loads(sample.payload.to_bytes()))

    def on_urdf(sample) -> None:  # type: ignore[no-untyped-def]
        with lock:
            urdfs.append(bytes(sample.payload.to_bytes()))

    session.declare_subscriber(keys.model_info(), on_info)
    session.declare_subscriber(keys.model_urdf(), on_urdf)
    # modelgen is up once its liveliness token is.
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        if list(session.liveliness().get(keys.alive("arm", "modelgen"), timeout=1)):
            break
        time.sleep(0.1)
    else:
        pytest.fail("modelgen did not come up")
    # Its token can be seen before its subscription has reached the router: wait for that too,
    # or the first replayed sequence may go to nobody.
    probe = session.declare_publisher(keys.discovery_sequence())
    deadline = time.monotonic() + 30
    while not probe.matching_status.matching:
        assert time.monotonic() < deadline, "modelgen never subscribed to the sequence"
        time.sleep(0.05)
    probe.undeclare()

    # Original timing, slowed down: modelgen builds only the newest of sequences that arrive
    # while it is busy, so on a loaded CI machine the 0.3 s gaps of the recording could let
    # one be superseded. At half speed each model is built before the next sequence.
    stats = replay(session, FIXTURE, rate=0.5, topics=[keys.discovery_sequence()], as_robot=None)
    assert stats.messages == 3
    deadline = time.monotonic() + 20
    while time.monotonic() < deadline and len(infos) < 3:
        time.sleep(0.05)
    with lock:
        assert [i["model_id"] for i in infos] == [i["model_id"] for i in recorded_infos]
        assert [i["sequence"] for i in infos] == [i["sequence"] for i in recorded_infos]
        assert urdfs == recorded_urdfs
