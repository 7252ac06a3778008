"""A supervised service outlives no dead supervisor, even when no death signal reaches it
and its clean stop hangs (common.fabric.service: SUPERVISOR_ENV, Service.ORPHAN_EXIT_S).

``moirs up`` also asks the kernel for a SIGTERM when it dies (tests/system/test_system.py); this is
the second line, tested alone: the "supervisor" here arms no death signal at all.
"""

from __future__ import annotations

import subprocess
import sys
import textwrap
import time
from pathlib import Path

from common.fabric.service import SUPERVISOR_ENV, Service

SUPERVISOR = textwrap.dedent(
    """
    import os, subprocess, sys, time
    env = {**os.environ, SUPERVISOR_ENV: str(os.getpid())}
    child = subprocess.Popen([sys.executable, "-c", sys.argv[1]], env=env)
    print(child.pid, flush=True)
    time.sleep(120)
    """
).replace("SUPERVISOR_ENV", repr(SUPERVISOR_ENV))

CHILD = textwrap.dedent(
    """
    import sys, time, zenoh
    from common.fabric.service import Service
    from common.fabric.zenoh_conf import make_config
    with zenoh.open(make_config(connect=[sys.argv[1]])) as session:
        with Service(session, "arm", "orphan") as svc:
            open(sys.argv[2], "w").write("up")
            svc.wait()
            time.sleep(60)  # a clean stop that hangs: only the orphan exit ends it
    """
)


def _running(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().split()[2] != "Z"
    except OSError:
        return False


def test_a_service_whose_supervisor_died_silently_exits_even_if_its_stop_hangs(
    zenoh_router: object, subprocess_env: dict[str, str], tmp_path: Path
) -> None:
    ready = tmp_path / "ready"
    endpoint = zenoh_router.endpoint  # type: ignore[attr-defined]
    child_code = CHILD.replace("sys.argv[1]", repr(endpoint)).replace(
        "sys.argv[2]", repr(str(ready))
    )
    supervisor = subprocess.Popen(
        [sys.executable, "-c", SUPERVISOR, child_code],
        stdout=subprocess.PIPE,
        env=subprocess_env,
        text=True,
    )
    assert supervisor.stdout is not None
    child = int(supervisor.stdout.readline())
    try:
        deadline = time.monotonic() + 60
        while not ready.exists():  # the service is up: its wait loop is running
            assert time.monotonic() < deadline, "the supervised service did not start"
            assert _running(child), "the supervised service died on its own"
            time.sleep(0.05)
        assert _running(child)
        supervisor.kill()  # no death signal was armed: only the orphan check can see it
        supervisor.wait(10)
        killed = time.monotonic()
        while _running(child) and time.monotonic() - killed < 30:
            time.sleep(0.05)
        gone_after_s = time.monotonic() - killed
        assert not _running(child), "the orphaned service is still running after 30 s"
        # found within the wait loop's 0.2 s, then the hung stop cut at ORPHAN_EXIT_S
        assert Service.ORPHAN_EXIT_S - 0.5 < gone_after_s < Service.ORPHAN_EXIT_S + 10
    finally:
        supervisor.kill()
        if _running(child):
            subprocess.run(["kill", "-9", str(child)], check=False)
