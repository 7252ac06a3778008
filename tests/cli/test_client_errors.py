"""Clean client errors (issue 17 item 2): no router, or nobody answering, is one line and status 1.

Every client command and every service is run as a user runs it, against a free loopback port
that nothing listens on. The commands start together, so the test costs about one start-up.
"""

from __future__ import annotations

import socket
import subprocess
from pathlib import Path

import pytest

from tests.conftest import MOIRS, REPO, run_moirs

pytestmark = pytest.mark.slow


def _closed_endpoint() -> str:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    return f"tcp/127.0.0.1:{port}"  # closed again: nothing listens there now


def _commands(tmp_path: Path) -> dict[str, list[str]]:
    return {
        "plan": ["plan", "--joints", "30,-20,45", "--deg"],
        "status": ["status"],
        "view": ["view", "--port", "0"],
        "replay": ["replay", str(REPO / "tests" / "fixtures" / "plug_run.mcap")],
        "record": ["record", "-o", str(tmp_path / "rec.mcap")],
        "sim": ["sim"],
        "discovery": ["discovery"],
        "modelgen": ["modelgen"],
        "planner": ["planner"],
        "actuator-bus": ["actuator-bus"],
    }


def test_every_client_command_says_the_router_is_unreachable_in_one_line(
    subprocess_env, tmp_path: Path
) -> None:
    endpoint = _closed_endpoint()
    procs = {
        name: subprocess.Popen(
            [*MOIRS, *argv, "--connect", endpoint],
            env=subprocess_env,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for name, argv in _commands(tmp_path).items()
    }
    failures = []
    for name, proc in procs.items():
        try:
            _out, err = proc.communicate(timeout=90)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.communicate()
            failures.append(f"{name}: still running after 90 s")
            continue
        lines = err.strip().splitlines()
        problems = []
        if proc.returncode != 1:
            problems.append(f"exit status {proc.returncode}, expected 1")
        if len(lines) != 1:
            problems.append(f"{len(lines)} lines on stderr, expected 1")
        text = err.strip()
        for needle in (f"moirs {name}: error:", endpoint, "moirs up", "--connect"):
            if needle not in text:
                problems.append(f"{needle!r} missing")
        for noise in ("Traceback", ".cargo", "ZError"):
            if noise in text:
                problems.append(f"{noise!r} in the line")
        if problems:
            failures.append(f"{name}: {'; '.join(problems)}: stderr {err[-400:]!r}")
    assert not failures, "\n".join(failures)


def test_no_planner_answering_is_one_line_naming_the_key(zenoh_router, subprocess_env) -> None:
    result = run_moirs(
        "plan",
        "--joints",
        "0.1,0.2,0.3",
        "--wait",
        "1",
        "--connect",
        zenoh_router.endpoint,
        env=subprocess_env,
    )
    assert result.returncode == 1, result.stderr
    assert result.stderr.strip() == (
        "moirs plan: error: no planner answered on moirs/arm/planner/plan within 1 s: "
        "is the planner running? (`moirs up` starts it)"
    )


def test_a_bad_argument_still_exits_2(subprocess_env) -> None:
    result = run_moirs(
        "plan", "--joints", "x,y", "--connect", _closed_endpoint(), env=subprocess_env
    )
    assert result.returncode == 2
    assert result.stderr.count("\n") == 1 and "'x,y'" in result.stderr


def test_status_wait_on_a_system_that_is_not_ready_exits_7_not_1(
    zenoh_router, subprocess_env
) -> None:
    # a router and no service: reached, so not 1 ("no router"), but never ready
    result = run_moirs(
        "status", "--wait", "0.3", "--connect", zenoh_router.endpoint, env=subprocess_env
    )
    assert result.returncode == 7, result.stderr
    assert "moirs status: not ready within 0.3 s: there is no model" in result.stderr
