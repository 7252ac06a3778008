"""The docs' commands that need a running system, against one ``moirs up`` for the module.

The system is the README's: ``moirs up`` with its defaults (the farm-cell arm, recording on),
only on a free port of this suite's range; every command gets ``--connect`` to it. Readiness
is what the services say on ``moirs/{robot}/status/*`` (:class:`StatusBoard`), never a
sleep. The tests run in the page's order: the banner, the tour, the screenshot's caption,
the plan lines of docs/planner.md, then the plug snippet (it changes the arm) and
``moirs plug`` back to the default arm.
"""

from __future__ import annotations

import json
import os
import re
import shlex
import shutil
import signal
import socket
import subprocess
import sys
import threading
from collections.abc import Iterator
from contextlib import redirect_stdout
from dataclasses import dataclass, field
from io import StringIO
from pathlib import Path

import pytest
import zenoh

from common.fabric import keys
from common.fabric.readiness import StatusBoard
from common.fabric.zenoh_conf import make_config, open_session
from moirs.commands.up import SERVICES
from moirs.commands.up_story import SILENT_S, STATUS_NAME
from tests.conftest import MOIRS, REPO, wait_for
from tests.docs.test_docs import ALL_BLOCKS, command_lines

DEFAULT_ARM = "H1-L3(pivot=90,port=45)-L1"
DEFAULT_MODEL = "mod3-e151ce71faf8"
#: this suite's loopback ports (the DOCS helper's range)
PORTS = range(26400, 26500)
#: commands that talk to the system (the others run on their own)
LIVE_COMMANDS = {"plan", "view", "replay", "plug", "status", "design"}


def _env() -> dict[str, str]:
    # The user's environment (its HOME holds the planner's numba cache: a fresh one would
    # compile for minutes), with this checkout first on the path.
    return {**os.environ, "PYTHONPATH": str(REPO)}


def _free_port() -> int:
    for port in PORTS:
        with socket.socket() as probe:
            try:
                probe.bind(("127.0.0.1", port))
            except OSError:
                continue
            return port
    raise RuntimeError(f"no free port in {PORTS}")


@dataclass
class System:
    endpoint: str
    process: subprocess.Popen[str]
    session: zenoh.Session
    board: StatusBoard
    log_dir: Path
    workdir: Path
    lines: list[str] = field(default_factory=list)

    @property
    def output(self) -> str:
        return "".join(self.lines)

    def env(self) -> dict[str, str]:
        return _env()

    def argv(self, line: str) -> list[str]:
        """A documented ``moirs`` line as argv, pointed at this system."""
        words = shlex.split(line)
        assert words[0] == "moirs", line
        if words[1] in LIVE_COMMANDS:
            words += ["--connect", self.endpoint]
        return [*MOIRS, *words[1:]]

    def run(self, line: str, timeout_s: float = 300.0) -> subprocess.CompletedProcess[str]:
        return subprocess.run(
            self.argv(line),
            cwd=self.workdir,
            env=self.env(),
            capture_output=True,
            text=True,
            timeout=timeout_s,
        )

    def ready(self, model_id: str | None = None) -> str:
        wanted = [STATUS_NAME.get(n, n) for n in (*SERVICES, "record")]
        return self.board.wait_ready(wanted, 300.0, model_id, silent_s=SILENT_S)


@pytest.fixture(scope="module")
def system(tmp_path_factory: pytest.TempPathFactory) -> Iterator[System]:
    workdir = tmp_path_factory.mktemp("docs_live")
    shutil.copytree(REPO / "examples", workdir / "examples")
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    log_dir = workdir / "logs"
    process = subprocess.Popen(
        [*MOIRS, "up", "--listen", endpoint, "--log-dir", str(log_dir)],
        cwd=workdir,
        env=_env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    lines: list[str] = []

    def read() -> None:
        assert process.stdout is not None
        for line in process.stdout:
            lines.append(line)

    threading.Thread(target=read, daemon=True).start()
    try:
        # the router comes up with moirs up: open_session retries until it listens
        session = open_session(make_config(mode="client", connect=[endpoint]), 120.0)
    except BaseException:
        process.kill()
        raise
    board = StatusBoard(session)
    system = System(endpoint, process, session, board, log_dir, workdir, lines)
    try:
        system.ready()
        yield system
    finally:
        board.close()
        session.close()
        process.send_signal(signal.SIGINT)
        try:
            process.wait(60.0)
        finally:
            if process.poll() is None:
                process.kill()


def _block(page: str, start: str) -> str:
    return next(
        b.text
        for b in ALL_BLOCKS
        if str(b.path.relative_to(REPO)) == page and b.text.startswith(start)
    )


def test_the_banner_of_moirs_up(system: System) -> None:
    banner = _block("README.md", "moirs up: Zenoh router")
    assert f"simulated arm: {DEFAULT_ARM}" in banner
    wait_for(lambda: "model ready:" in system.output, 60.0, "the model ready line")
    out = system.output
    assert f"Zenoh router on {system.endpoint}" in out, out
    assert f"simulated arm: {DEFAULT_ARM}" in out, out
    assert re.search(r"recording: .*\.mcap", out), out
    ready = re.search(r"model ready: (\S+)\s+model id (\S+)\s+\((\d) DoF\)", out)
    assert ready, out
    assert ready.groups() == (DEFAULT_ARM, DEFAULT_MODEL, "3")
    # the README's sample shows the same facts
    assert re.search(r"model ready: (\S+)\s+model id (\S+)\s+\((\d) DoF\)", banner).groups() == (  # type: ignore[union-attr]
        DEFAULT_ARM,
        DEFAULT_MODEL,
        "3",
    )


def _view(system: System, line: str) -> None:
    child = subprocess.Popen(
        system.argv(line + " --port 0"),
        cwd=system.workdir,
        env=system.env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    lines: list[str] = []
    seen = threading.Event()

    def read() -> None:
        assert child.stdout is not None
        for text in child.stdout:
            lines.append(text)
            if re.search(r"http://127\.0\.0\.1:\d+/", text):
                seen.set()

    threading.Thread(target=read, daemon=True).start()
    try:
        assert seen.wait(180.0), "".join(lines)
        # the live view follows the system: its liveliness token is there
        wait_for(lambda: "viewer" in system.board.alive(), 30.0, "the viewer's token")
    finally:
        child.send_signal(signal.SIGINT)
        child.wait(30.0)
    assert child.returncode in (0, 130), "".join(lines)
    assert "Traceback" not in "".join(lines), "".join(lines)


def _replay(system: System, line: str) -> None:
    recordings = sorted(system.log_dir.glob("moirs-*.mcap"))
    assert recordings, f"no recording in {system.log_dir}"
    argv = system.argv(line.replace("logs/moirs-*.mcap", str(recordings[-1])))
    got = threading.Event()
    subscriber = system.session.declare_subscriber(
        keys.bus_joint_states("replay"), lambda _sample: got.set()
    )
    child = subprocess.Popen(
        argv,
        cwd=system.workdir,
        env=system.env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        assert got.wait(120.0), "no joint state of robot 'replay'"
    finally:
        subscriber.undeclare()
        if child.poll() is None:
            child.send_signal(signal.SIGINT)
        out, _ = child.communicate(timeout=30.0)
    assert child.returncode in (0, 130), out
    assert "Traceback" not in out, out


def test_the_tour_in_its_order(system: System) -> None:
    tour = command_lines(
        next(
            b
            for b in ALL_BLOCKS
            if b.path.name == "README.md" and b.text.startswith("moirs plan --scene")
        )
    )
    assert len(tour) == 7, tour
    for line in tour:
        name = shlex.split(line)[1]
        if name in LIVE_COMMANDS:
            # As `moirs status --wait` would: under load the simulated chain can drop out
            # for a moment (a late heartbeat) and the model with it; the tour's commands
            # are for a system that is up, so each starts once every service says ready.
            system.ready()
        if name == "view":
            _view(system, line)
            continue
        if name == "replay":
            _replay(system, line)
            continue
        result = system.run(line)
        assert result.returncode == 0, f"{line}\n{result.stdout}\n{result.stderr}"
        if name == "plan":
            assert "Traceback" not in result.stderr
        elif name == "info":
            assert DEFAULT_MODEL in result.stdout
        elif name == "dh2seq":
            assert "sequence" in result.stdout
        elif name == "urdf":
            assert "<robot" in (system.workdir / "arm.urdf").read_text()


def test_the_screenshot_caption_command(system: System) -> None:
    readme = (REPO / "README.md").read_text()
    caption = re.search(r"!\[moirs view of the running system after [^`]*`(moirs [^`]+)`\]", readme)
    assert caption, "the live_view.png caption names no command"
    system.ready()
    result = system.run(caption.group(1))
    assert result.returncode == 0, f"{caption.group(1)}\n{result.stdout}\n{result.stderr}"


def test_the_plan_lines_of_planner_md(system: System) -> None:
    lines = command_lines(
        next(
            b
            for b in ALL_BLOCKS
            if b.path.name == "planner.md" and b.text.startswith("moirs planner ")
        )
    )
    assert shlex.split(lines[0])[1] == "planner"  # the service itself: moirs up runs it
    for line in lines[1:]:
        system.ready()
        result = system.run(line)
        assert result.returncode == 0, f"{line}\n{result.stdout}\n{result.stderr}"
        if "--json" in line:
            reply = json.loads(result.stdout)
            assert reply["joint_names"] == ["joint_1", "joint_2", "joint_3"]
            assert len(reply["points"]) >= 2


def test_the_example_scene_of_scene_md(system: System) -> None:
    text = (REPO / "docs" / "scene.md").read_text()
    line = re.search(r"`(moirs plan --scene examples/bench_cell\.json [^`]+)`", text)
    assert line, "docs/scene.md names no command for examples/bench_cell.json"
    system.ready()
    result = system.run(line.group(1))
    assert result.returncode == 0, f"{line.group(1)}\n{result.stdout}\n{result.stderr}"


def test_the_plug_snippet_of_the_readme(system: System) -> None:
    snippet = _block("README.md", "import json, zenoh")
    assert "make_config()" in snippet and "reply.err" in snippet and "wait_ready" in snippet
    code = snippet.replace("make_config()", f"make_config(connect=[{system.endpoint!r}])")
    out = StringIO()
    with redirect_stdout(out):
        exec(compile(code, "README.md snippet", "exec"), {"__name__": "snippet"})
    assert out.getvalue().strip() == f"{DEFAULT_ARM}-L4(port=30)"
    # and the system follows: every service ready on the plugged arm
    system.ready()
    assert system.board.model is not None


def test_moirs_plug_back_to_the_default_arm(system: System) -> None:
    block = _block(
        "docs/design.md", "moirs design --scene farm_cell --inventory H:3,L:3,links:3 --json"
    )
    line = next(line for line in command_lines_of(block) if line.startswith("moirs plug '"))
    result = system.run(line)
    assert result.returncode == 0, f"{line}\n{result.stdout}\n{result.stderr}"
    assert system.ready(DEFAULT_MODEL) == DEFAULT_MODEL


def command_lines_of(text: str) -> list[str]:
    return [line.split("  #")[0].strip() for line in text.splitlines() if line.startswith("moirs ")]


if __name__ == "__main__":  # pragma: no cover
    sys.exit(pytest.main([__file__, "-q"]))
