"""Shared fixtures: a real Zenoh router in this process, on a free loopback port.

Every Zenoh test connects to it over tcp/127.0.0.1 with multicast scouting off, so tests
never send off the machine and never see another test run's traffic.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
from hypothesis import settings

# Property tests run in CI on 2 cores: meaningful but bounded, and derandomized so that a
# red run can be reproduced. MOIRS_HYPOTHESIS_PROFILE=dev explores more.
settings.register_profile("ci", max_examples=60, deadline=None, derandomize=True)
settings.register_profile("dev", max_examples=300, deadline=None)
settings.load_profile(os.environ.get("MOIRS_HYPOTHESIS_PROFILE", "ci"))

REPO = Path(__file__).resolve().parents[1]
# The suite runs from a plain checkout too, without an installed package.
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

# A shell without job control starts its background commands with SIGINT ignored, and that
# is inherited down to every child: then the tests' Ctrl-C of a moirs child (tests/
# interrupting.py, the viewer's and the tour's processes) is ignored, and they run to their
# end (seen in a clean-clone run started in the background). A handled signal is reset to
# the default at exec, so the children start as from a terminal.
if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)

#: the argv prefix of a ``moirs`` child process, as a user runs it
MOIRS = [sys.executable, "-m", "moirs"]


def run_moirs(
    *args: str, env: dict[str, str] | None = None, timeout_s: float = 60.0
) -> subprocess.CompletedProcess[str]:
    """``python -m moirs ARGS`` to its end, with its text output; the status is not checked."""
    return subprocess.run(
        [*MOIRS, *args], env=env, capture_output=True, text=True, timeout=timeout_s, check=False
    )


@pytest.fixture(scope="session")
def zenoh_router() -> Iterator[object]:
    from common.fabric.zenoh_conf import start_router

    with start_router() as router:
        yield router


@pytest.fixture
def zenoh_session(zenoh_router: object) -> Iterator[Callable[[], object]]:
    """A factory of client sessions connected to the test router; all closed afterwards."""
    import zenoh

    sessions: list[zenoh.Session] = []

    def open_session() -> zenoh.Session:
        session = zenoh.open(zenoh_router.client_config())  # type: ignore[attr-defined]
        sessions.append(session)
        return session

    yield open_session
    for session in sessions:
        session.close()


@pytest.fixture
def subprocess_env() -> dict[str, str]:
    """Environment for a ``python -m moirs`` child: the repo importable, no ZENOH_CONFIG."""
    env = dict(os.environ)
    env.pop("ZENOH_CONFIG", None)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), env.get("PYTHONPATH", "")])
    return env


def wait_for(
    predicate: Callable[[], bool], timeout_s: float = 5.0, what: str = "", poll_s: float = 0.01
) -> None:
    """Poll ``predicate`` every ``poll_s`` until true, else fail the test naming ``what``."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return
        time.sleep(poll_s)
    pytest.fail(f"timed out after {timeout_s} s waiting for {what or predicate}")
