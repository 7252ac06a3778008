"""Ctrl-C is clean everywhere (issue 24 item 4): one line ``interrupted``, exit 130, no
traceback, and no process of the command left behind (design's workers included).

Each command runs as a real subprocess in its own process group, as a shell runs a
foreground job; once it has printed the line that says it is at work, SIGINT goes to the whole
group, as a terminal's Ctrl-C does. ``moirs plan --execute`` is interrupted in
tests/cli/test_cli_plan_execute.py, where an arm moves.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.conftest import REPO
from tests.interrupting import assert_clean, interrupt

pytestmark = pytest.mark.slow


def test_design_ends_its_workers(subprocess_env: dict[str, str]) -> None:
    result = interrupt(
        [
            "design",
            "--scene",
            "farm_cell",
            "--inventory",
            "H:3,L:3,links:3",
            "--workers",
            "2",
        ],
        " candidates",  # the first progress line: the pool is up
        subprocess_env,
    )
    assert_clean(result, progress=r"moirs design: class .* candidates")
    assert "moirs design: searching the assemblies" in result.before


def test_static_view(subprocess_env: dict[str, str]) -> None:
    result = interrupt(["view", "--sequence", "H1-L1", "--port", "0"], "on http://", subprocess_env)
    assert_clean(result)
    assert "moirs view: starting the static view of H1-L1" in result.before


def test_live_view(zenoh_router, subprocess_env: dict[str, str]) -> None:
    endpoint = zenoh_router.endpoint  # type: ignore[attr-defined]
    argv = ["view", "--port", "0", "--robot", "cliview", "--connect", endpoint]
    assert_clean(interrupt(argv, "moirs view: http://", subprocess_env))


def test_replay(zenoh_router, subprocess_env: dict[str, str]) -> None:
    recording = Path(REPO, "tests", "fixtures", "plug_run.mcap")
    endpoint = zenoh_router.endpoint  # type: ignore[attr-defined]
    # a 2.2 s recording at 1 % speed: minutes of replay, mostly asleep between messages
    argv = ["replay", str(recording), "--rate", "0.01", "--as", "clireplay", "--connect", endpoint]
    result = interrupt(argv, "moirs replay: replaying", subprocess_env)
    assert_clean(result, progress=r"moirs replay: \d+ of 33 messages$")
    assert "(33 messages) at 0.01x" in result.before


def test_export_leaves_no_half_bag(tmp_path: Path, subprocess_env: dict[str, str]) -> None:
    from common.fabric import keys
    from common.fabric.messages import JointState
    from common.fabric.service import encode_payload
    from services.recorder.mcap_log import McapLog

    recording, bag = tmp_path / "long.mcap", tmp_path / "bag"
    # 40,000 joint states: seconds of export; the Ctrl-C comes at its first progress line
    data, encoding = encode_payload(JointState(0, ("joint_1", "joint_2"), (0.1, 0.2), (), ()))
    with McapLog(str(recording)) as log:
        channel = log.register_channel(keys.bus_joint_states(), str(encoding))
        for i in range(40_000):
            log.write(channel, data, 1_700_000_000_000_000_000 + i * 10_000_000, 0)
    result = interrupt(["export", "--ros2", str(recording), str(bag)], " MB", subprocess_env)
    assert_clean(
        result,
        f"moirs export: removed the unfinished {bag}",
        progress=r"moirs export: [\d.]+ of [\d.]+ MB",
    )
    assert not bag.exists(), "a Ctrl-C left a half bag that would pass for a whole one"
