"""A SIGKILLed recorder's successor catches up from the supervisor's cache (issue 21 item 5).

Real parts: a router and a :class:`~services.recorder.cache.RecentCache` on its session (as
``moirs up`` runs them), ``moirs record`` as a process, SIGKILLed mid-stream and started again
on the same ``-o``, a publisher at 200 Hz. Across both parts, at most 0.5 s of the counter may
be missing (goal: none); ``bench/bench_recorder.py --kills`` measures it under load.
"""

from __future__ import annotations

import signal
import subprocess
import threading
import time
from pathlib import Path

import pytest
import zenoh

from common.fabric import keys
from common.fabric.zenoh_conf import start_router
from services.recorder.cache import RecentCache
from services.recorder.files import run_files
from services.recorder.replay import iter_recording
from tests.conftest import MOIRS, wait_for

pytestmark = pytest.mark.slow

KEY = "moirs/arm/test/counter"
RATE_HZ = 200


def _recorder(endpoint: str, output: Path, env: dict[str, str]) -> subprocess.Popen[bytes]:
    return subprocess.Popen(
        [*MOIRS, "record", "-o", str(output), "--connect", endpoint, "--no-foxglove"],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )


def test_a_restarted_recorder_loses_at_most_half_a_second(
    subprocess_env: dict[str, str], tmp_path: Path
) -> None:
    output = tmp_path / "run.mcap"
    sent: list[float] = []
    stop = threading.Event()
    with start_router() as router, RecentCache(router.session, "arm"):
        session = zenoh.open(router.client_config())
        alive: list[bool] = []
        watch = session.liveliness().declare_subscriber(
            keys.alive("arm", "recorder"),
            lambda s: alive.append(s.kind == zenoh.SampleKind.PUT),
        )
        publisher = session.declare_publisher(KEY, congestion_control=zenoh.CongestionControl.BLOCK)

        def publish() -> None:
            while not stop.is_set():
                sent.append(time.monotonic())
                publisher.put(str(len(sent) - 1).encode())
                time.sleep(1 / RATE_HZ)

        first = _recorder(router.endpoint, output, subprocess_env)
        try:
            wait_for(lambda: alive == [True], timeout_s=90, what="the first recorder")
            thread = threading.Thread(target=publish, daemon=True)
            thread.start()
            time.sleep(1.5)
            first.send_signal(signal.SIGKILL)
            first.wait(timeout=10)
            killed_at = len(sent)
            time.sleep(0.5)  # the supervisor takes a while to restart it
            second = _recorder(router.endpoint, output, subprocess_env)
            wait_for(lambda: alive[-1:] == [True] and len(alive) == 3, 90, "the second recorder")
            time.sleep(1.0)
            stop.set()
            thread.join(5)
            second.terminate()
            assert second.wait(timeout=30) == 0
        finally:
            stop.set()
            for proc in (first,):
                if proc.poll() is None:
                    proc.kill()
            watch.undeclare()
            session.close()
    parts = run_files(output)
    assert len(parts) == 2, parts
    got = {
        int(message.data)
        for part in parts
        for channel, message in iter_recording(part)
        if channel.topic == KEY
    }
    missing = [i for i in range(len(sent)) if i not in got]
    lost_s = len(missing) / RATE_HZ
    print(f"sent {len(sent)}, killed at {killed_at}, missing {len(missing)} ({lost_s:.3f} s)")
    assert got and max(got) > killed_at + RATE_HZ // 2, "the second recorder recorded"
    assert lost_s <= 0.5, f"{len(missing)} counters lost around the kill: {missing[:20]}..."
