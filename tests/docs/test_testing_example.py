"""docs/testing.md's example, run as written: a client's reaction to a plug, from a recording.

The recording is made here the way the page says a user makes it (``moirs up --record``, then
``moirs plug L1``), with the plugin's own ``moirs_system`` fixture; the example's test is the
code between the markers below, which the page shows verbatim (a test checks they match).
"""

from __future__ import annotations

import json
import re
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from moirs.testing import plugin as _plugin
from moirs.testing import wait_until

# The plugin's fixtures, for a venv installed before its entry point existed (with the entry
# point, pytest has them already and these are the same functions).
moirs_replay = _plugin.moirs_replay
moirs_router = _plugin.moirs_router
moirs_router_session = _plugin.moirs_router_session

DOC = Path(__file__).parents[2] / "docs" / "testing.md"

# --- example start
import json  # noqa: E402, F811
from pathlib import Path  # noqa: E402

from moirs.testing import wait_until  # noqa: E402, F811


class ArmWatcher:
    """The code under test: follows the arm's model and counts how often its size changed."""

    def __init__(self, session: Any, robot: str) -> None:
        self.dof: int | None = None
        self.changes = 0
        self._lock = threading.Lock()
        self._sub = session.declare_subscriber(f"moirs/{robot}/model/info", self._on_info)

    def _on_info(self, sample: Any) -> None:
        dof = json.loads(sample.payload.to_bytes())["dof"]
        with self._lock:
            if dof != self.dof:
                self.dof, self.changes = dof, self.changes + 1


def test_the_watcher_follows_a_plug(
    moirs_replay: Any, moirs_router_session: Any, plug_recording: Path
) -> None:
    session = moirs_router_session
    watcher = ArmWatcher(session, robot="replay")  # a replay goes out as robot "replay"
    replay = moirs_replay(plug_recording, session=session)  # sends nothing yet

    before = json.loads(replay.until_key("moirs/replay/model/info").data)
    wait_until(lambda: watcher.dof == before["dof"], 10, "the watcher to see the first model")
    assert watcher.changes == 1

    # play on to the model of the plugged arm, and no further
    after = replay.until(
        lambda m: m.key == "moirs/replay/model/info" and json.loads(m.data)["dof"] > before["dof"]
    )
    wait_until(lambda: watcher.changes == 2, 10, "the watcher to see the plug")
    assert watcher.dof == json.loads(after.data)["dof"] == before["dof"] + 1


# --- example end


@pytest.fixture(scope="module")
def plug_recording(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    """``moirs up --record plug.mcap``, ``moirs plug L1``, Ctrl-C: as docs/testing.md says."""
    from moirs.harness import UpProcess

    path = tmp_path_factory.mktemp("rec") / "plug.mcap"
    only = ("sim", "discovery", "modelgen")
    with UpProcess(tmp_path_factory.mktemp("up"), only=only, record=path) as up:
        first = up.wait_ready(timeout_s=180)
        ack = up.plug("L1")
        assert ack.details["model_id"] != first
        up.wait_ready(timeout_s=120, model_id=ack.details["model_id"])
        code, output = up.stop()
        assert code == 130, output  # a clean stop after Ctrl-C, as for every moirs command
    yield path


def test_the_page_shows_the_example_as_it_runs() -> None:
    source = Path(__file__).read_text()
    example = source.split("# --- example start\n")[1].split("# --- example end")[0]
    example = re.sub(r"  # noqa: [A-Z0-9, ]+", "", example).strip()
    blocks = re.findall(r"```python\n(.*?)```", DOC.read_text(), re.DOTALL)
    assert any(example in block for block in blocks), "docs/testing.md's example is not current"


def test_the_replay_clock_only_moves_when_told(
    moirs_replay: Any, moirs_router_session: Any, plug_recording: Path
) -> None:
    from moirs.testing import SampleLog

    with SampleLog(moirs_router_session, "moirs/replay/**") as log:
        replay = moirs_replay(plug_recording, session=moirs_router_session)
        assert replay.messages and not replay.sent and replay.now_s == 0.0
        keys = {m.key for m in replay.messages}
        # state only, under robot "replay": no command (sim/plug) and nothing of "arm"
        assert not any("/sim/" in k or "/bus/trajectory" in k for k in keys), keys
        assert all(k.startswith("moirs/replay/") or k.startswith("@") for k in keys), keys
        first = replay.messages[0]
        sent = replay.advance_to(first.t_s)
        assert sent and sent[0] == first and replay.now_s == first.t_s

        # only samples come back to the log: not "@..." keys, nor liveliness tokens
        # (alive/, modules/), which the replay declares as tokens rather than puts
        def samples_in(messages: Any) -> int:
            return sum(
                m.key.startswith("moirs/replay/") and not re.search(r"/(alive|modules)/", m.key)
                for m in messages
            )

        wait_until(lambda: len(log.samples) >= samples_in(sent), 30, "the first messages")
        with pytest.raises(ValueError, match="forward"):
            replay.advance_to(first.t_s - 1)
        rest = replay.to_end()
        assert replay.done and len(sent) + len(rest) == len(replay.messages)
        total = samples_in(replay.messages)
        assert total > 0
        wait_until(lambda: len(log.samples) >= total, 30, "every replayed sample")
        with pytest.raises(LookupError):
            replay.until_key("moirs/replay/model/info")


def test_the_plugin_is_registered_and_its_fixtures_do_not_clash(
    pytestconfig: pytest.Config,
) -> None:
    plugin = pytestconfig.pluginmanager.get_plugin("moirs")
    if plugin is None:  # run from a tree whose venv predates the entry point
        import moirs.testing.plugin as plugin
    names = {n for n in dir(plugin) if n.startswith("moirs_")}
    assert {"moirs_system", "moirs_session", "moirs_replay", "moirs_router"} <= names
    import tests.conftest as conftest

    assert not names & set(dir(conftest))
