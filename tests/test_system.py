"""The whole system as a user runs it: ``moirs up`` as a subprocess, a plain Zenoh client.

The client gets URDF, SRDF and info, checks them against ``moirs urdf`` and ``moirs info``
for the same sequence, plugs a module through ``sim/plug`` and sees the new model. Ctrl-C
then stops everything, leaving no orphan processes and a valid MCAP file.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh
from mcap.reader import make_reader

from common import keys
from common.zenoh_conf import free_tcp_port, make_config, open_session

SEQUENCE = "H1-L3(pivot=90,port=45)-L1"


def _moirs(*args: str) -> str:
    out = subprocess.run(
        [sys.executable, "-m", "moirs", *args],
        capture_output=True,
        text=True,
        timeout=60,
        check=True,
    )
    return out.stdout


def _get(session: zenoh.Session, key: str) -> bytes | None:
    for reply in session.get(key, timeout=2.0):
        if reply.ok is not None:
            return bytes(reply.ok.payload.to_bytes())
    return None


def _wait_info(session: zenoh.Session, predicate, timeout_s: float) -> dict:  # type: ignore[no-untyped-def]
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        data = _get(session, keys.model_info())
        if data is not None:
            info = json.loads(data)
            if predicate(info):
                return dict(info)
        time.sleep(0.2)
    raise AssertionError(f"no model/info matching within {timeout_s} s")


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


@pytest.fixture(scope="module")
def system(
    tmp_path_factory: pytest.TempPathFactory,
) -> Iterator[tuple[subprocess.Popen[str], zenoh.Session, Path]]:
    tmp = tmp_path_factory.mktemp("up")
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "moirs",
            "up",
            "--listen",
            endpoint,
            "--log-dir",
            str(tmp),
            "--record",
            str(tmp / "run.mcap"),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    session = open_session(make_config(mode="client", connect=[endpoint]), timeout_s=30)
    try:
        yield proc, session, tmp
    finally:
        session.close()
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(30)
            except subprocess.TimeoutExpired:
                proc.kill()


def test_models_match_the_cli_then_follow_a_plug(system) -> None:  # type: ignore[no-untyped-def]
    _, session, _ = system
    info = _wait_info(session, lambda i: i.get("dof") == 3, timeout_s=60)
    urdf = _get(session, keys.model_urdf())
    srdf = _get(session, keys.model_srdf())
    assert urdf is not None and srdf is not None
    assert urdf.decode() == _moirs("urdf", SEQUENCE)
    cli_info = json.loads(_moirs("info", SEQUENCE, "--json"))
    for field in ("model_id", "dof", "joint_names"):
        assert info[field] == cli_info[field], field
    assert info["model_id"] in urdf.decode() or info["sequence"] == cli_info["sequence"]
    assert b"disable_collisions" in srdf

    session.put(keys.sim_plug(), json.dumps({"unit": "L1"}))
    new = _wait_info(session, lambda i: i.get("dof") == 4, timeout_s=30)
    assert new["model_id"] != info["model_id"]
    assert new["sequence"] == SEQUENCE + "-L1"
    new_urdf = _get(session, keys.model_urdf())
    assert new_urdf is not None and b"joint_4" in new_urdf


def test_ctrl_c_leaves_no_orphans_and_a_valid_mcap(system) -> None:  # type: ignore[no-untyped-def]
    proc, session, tmp = system
    _wait_info(session, lambda i: i.get("dof", 0) >= 3, timeout_s=60)
    children = _descendants(proc.pid)
    assert len(children) >= 4, children
    proc.send_signal(signal.SIGINT)
    output, _ = proc.communicate(timeout=60)
    assert proc.returncode == 0, output
    assert "model ready:" in output and "stopped" in output
    alive = {pid for pid in children if _pid_alive(pid)}
    assert not alive, f"orphans left: {alive}"
    with (tmp / "run.mcap").open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        topics = {ch.topic for ch in summary.channels.values()}
    assert keys.model_urdf() in topics and keys.discovery_sequence() in topics


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # A zombie is dead but not yet reaped by its (dead) parent.
    try:
        return "Z" not in Path(f"/proc/{pid}/stat").read_text().split()[2]
    except OSError:
        return False
