"""The whole system as a user runs it: ``moirs up`` as a subprocess, a plain Zenoh client.

The client waits until every service is ready on the chain's model (their status keys), gets
URDF, SRDF and info, checks them against ``moirs urdf`` and ``moirs info`` for the same
sequence, plugs a module through ``sim/plug`` as a query (the simulator's Ack names the new
chain's model id) and waits for the system to be ready on that model. ``moirs status`` prints
the same. Ctrl-C then stops everything, leaving no orphan processes and a valid MCAP file, and
the console has told the story: each chain change, then ``model ready`` tied to it.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from mcap.reader import make_reader

from common.fabric import keys
from common.fabric.messages import Ack
from common.fabric.service import ReplyError, request
from moirs.harness import CommandRefused, UpProcess, get_bytes
from tests.conftest import run_moirs

SEQUENCE = "H1-L3(pivot=90,port=45)-L1"


def _moirs(*args: str) -> str:
    out = run_moirs(*args)
    assert out.returncode == 0, out.stderr
    return out.stdout


def _descendants(pid: int) -> set[int]:
    out = subprocess.run(
        ["ps", "-e", "-o", "pid=,ppid="], capture_output=True, text=True, check=True
    )
    children: dict[int, list[int]] = {}
    for line in out.stdout.splitlines():
        p, pp = (int(x) for x in line.split())
        children.setdefault(pp, []).append(p)
    found, todo = set(), [pid]
    while todo:
        for c in children.get(todo.pop(), []):
            found.add(c)
            todo.append(c)
    return found


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # A zombie is dead, only not yet reaped.
    try:
        return "Z" not in Path(f"/proc/{pid}/stat").read_text().split()[2]
    except OSError:
        return False


@pytest.fixture(scope="module")
def system(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[UpProcess, Path]]:
    tmp = tmp_path_factory.mktemp("up")
    up = UpProcess(tmp, record=tmp / "run.mcap", capture=True)
    try:
        yield up, tmp
    finally:
        up.stop()


def test_models_match_the_cli_then_follow_a_plug(system: tuple[UpProcess, Path]) -> None:
    up, _ = system
    model_id = up.wait_ready()
    info = up.wait_info(lambda i: i.get("model_id") == model_id)
    assert info["dof"] == 3
    urdf = get_bytes(up.session, keys.model_urdf())
    srdf = get_bytes(up.session, keys.model_srdf())
    assert urdf is not None and srdf is not None
    assert urdf.decode() == _moirs("urdf", SEQUENCE)
    cli_info = json.loads(_moirs("info", SEQUENCE, "--json"))
    for field in ("model_id", "sequence", "dof", "joint_names"):
        assert info[field] == cli_info[field], field
    assert b"disable_collisions" in srdf

    ack = up.plug("L1")
    assert ack.details["sequence"] == SEQUENCE + "-L1" and ack.details["modules"] == 4
    ready_on = up.wait_ready(model_id=ack.details["model_id"])
    new = up.wait_info(lambda i: i.get("model_id") == ready_on, timeout_s=30)
    assert new["model_id"] != info["model_id"] and new["dof"] == 4
    assert new["sequence"] == SEQUENCE + "-L1"
    new_urdf = get_bytes(up.session, keys.model_urdf())
    assert new_urdf is not None and b'name="joint_4"' in new_urdf
    # One model at a time: the URDF the queryable answers with belongs to the new info.
    assert new_urdf.decode() == _moirs("urdf", new["sequence"])


def test_a_bad_plug_or_unplug_is_refused_with_the_reason(system: tuple[UpProcess, Path]) -> None:
    up, _ = system
    with pytest.raises(CommandRefused, match="cannot plug 'X9'") as bad_unit:
        up.plug("X9")
    assert bad_unit.value.ack.result == "refused"
    with pytest.raises(CommandRefused, match="unplug position 99 is not on the chain"):
        up.unplug(99)
    with pytest.raises(ReplyError) as bad_payload:  # not a Plug at all: a bad request
        request(up.session, keys.sim_plug(), Ack, (b'{"unit": 7}', "application/json"))
    assert bad_payload.value.kind == "bad_request"


def test_moirs_status_prints_every_service_ready(system: tuple[UpProcess, Path]) -> None:
    up, _ = system
    model_id = up.wait_ready()
    out = run_moirs("status", "--json", "--connect", up.endpoint, "--wait", "60")
    assert out.returncode == 0, out.stderr
    doc = json.loads(out.stdout)
    assert doc["ready"] is True and doc["model_id"] == model_id
    states = {row["service"]: (row["state"], row["model_id"]) for row in doc["services"]}
    for name in ("sim", "modelgen", "up"):  # up: moirs up itself, ready once every child is
        assert states[name] == ("ready", model_id), states
    text = _moirs("status", "--connect", up.endpoint, "--wait", "60")  # a busy chain may flap
    assert f"model {model_id}: ready" in text and "modelgen" in text


def _child_running(up: UpProcess, command: str) -> int | None:
    for pid in _descendants(up.process.pid):
        try:
            argv = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if b"moirs" in argv and command.encode() in argv and _pid_alive(pid):
            return pid
    return None


def test_a_crashed_service_is_restarted(system: tuple[UpProcess, Path]) -> None:
    up, _ = system
    up.wait_info(lambda i: i.get("dof", 0) >= 3)
    pid = _child_running(up, "modelgen")
    assert pid is not None
    os.kill(pid, signal.SIGKILL)
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        new_pid = _child_running(up, "modelgen")
        if new_pid is not None and new_pid != pid:
            break
        time.sleep(0.1)
    else:
        pytest.fail("modelgen was not restarted")
    # The new modelgen asks discovery for the latest sequence and serves the model again.
    info = up.wait_info(lambda i: i.get("dof", 0) >= 3, timeout_s=30)
    assert info["model_id"]


def test_ctrl_c_leaves_no_orphans_and_a_valid_mcap(system: tuple[UpProcess, Path]) -> None:
    up, tmp = system
    up.wait_info(lambda i: i.get("dof", 0) >= 3)
    children = _descendants(up.process.pid)
    assert len(children) >= 4, children
    returncode, output = up.stop()
    # Ctrl-C ends `moirs up` as it ends every command: 130, after the story of the stop
    assert returncode == 130, output
    assert "model ready:" in output and "stopped" in output
    lines = output.splitlines()
    assert lines[-1] == "interrupted", output
    # the story: a chain line before each model ready line, which says what it followed
    ready = [i for i, line in enumerate(lines) if line.startswith("model ready:")]
    assert ready and all(" s after " in lines[i] for i in ready), output
    assert any(line.startswith("chain: ") for line in lines[: ready[0]]), output
    assert any("the recorder finished its file in" in line for line in lines), output
    alive = {pid for pid in children if _pid_alive(pid)}
    assert not alive, f"orphans left: {alive}"
    with (tmp / "run.mcap").open("rb") as f:
        summary = make_reader(f).get_summary()
        assert summary is not None and summary.statistics is not None
        topics = {ch.topic for ch in summary.channels.values()}
    assert keys.model_urdf() in topics and keys.discovery_sequence() in topics


def test_sigkill_of_moirs_up_takes_its_children_along(tmp_path: Path) -> None:
    up = UpProcess(tmp_path, only=("sim", "discovery"))
    try:
        # Wait until both are up and connected: a child still starting would die anyway when
        # it found no router, which would prove nothing.
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            alive = {
                str(r.ok.key_expr)
                for r in up.session.liveliness().get(keys.alive_all(), timeout=1)
                if r.ok is not None
            }
            if {keys.alive("arm", "sim"), keys.alive("arm", "discovery")} <= alive:
                break
            time.sleep(0.1)
        else:
            pytest.fail("sim and discovery did not come up")
        children = _descendants(up.process.pid)
        assert len(children) >= 2, children
        up.process.kill()  # no clean stop: the supervisor gets no chance to stop anything
        up.process.wait(10)
        deadline = time.monotonic() + 15
        while time.monotonic() < deadline and any(_pid_alive(p) for p in children):
            time.sleep(0.1)
        assert not {p for p in children if _pid_alive(p)}, "children outlived moirs up"
    finally:
        up.stop()
