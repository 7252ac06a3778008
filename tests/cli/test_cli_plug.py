"""``moirs plug SEQ`` and ``moirs plug --from design.json``: the simulated chain becomes the arm
(issue 24 item 6), checked on a real ``moirs up`` (simulator, discovery, modelgen) by its
``model/info``, which only changes once discovery has found every module.
"""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import pytest

from moirs.commands.up import DEFAULT_SEQUENCE
from moirs.harness import UpProcess
from tests.conftest import MOIRS, run_moirs

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def up(tmp_path_factory: pytest.TempPathFactory):  # type: ignore[no-untyped-def]
    with UpProcess(tmp_path_factory.mktemp("plug"), only=("sim", "discovery", "modelgen")) as up:
        up.wait_info(lambda i: i.get("sequence") == DEFAULT_SEQUENCE, timeout_s=90)
        yield up


def _plug(up: UpProcess, *argv: str, stdin: str | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [*MOIRS, "plug", *argv, "--connect", up.endpoint, "--plug-timeout", "90"],
        input=stdin,
        capture_output=True,
        text=True,
        timeout=180,
    )


def test_plug_a_sequence_keeps_the_shared_base_and_says_each_step(up: UpProcess) -> None:
    target = DEFAULT_SEQUENCE.rsplit("-", 1)[0] + "-L3"  # the last module changes: L1 -> L3
    out = _plug(up, target, "--json")
    assert out.returncode == 0, out.stderr
    report = json.loads(out.stdout)
    assert report["sequence"] == target and report["dof"] == 3
    assert report["unplugged_at"] == 3 and report["plugged"] == ["L3"]
    info = up.wait_info(lambda i: i.get("sequence") == target, timeout_s=10)
    assert info["model_id"] == report["model_id"]
    assert "moirs plug: plugged L3 at position 3" in out.stderr


def test_plug_the_best_arm_of_a_design_report_from_a_file_and_from_stdin(
    up: UpProcess, tmp_path: Path
) -> None:
    # the shape `moirs design --json` prints: the best arm first in "ranked"
    design = {"feasible": True, "ranked": [{"sequence": "H1-L1"}, {"sequence": "H1-L3-L1"}]}
    path = tmp_path / "design.json"
    path.write_text(json.dumps(design))
    out = _plug(up, "--from", str(path))
    assert out.returncode == 0, out.stderr
    assert out.stdout.startswith("plugged H1-L1: model ")
    up.wait_info(lambda i: i.get("sequence") == "H1-L1", timeout_s=10)

    out = _plug(up, "--from", "-", stdin=json.dumps({"sequence": DEFAULT_SEQUENCE}))
    assert out.returncode == 0, out.stderr
    up.wait_info(lambda i: i.get("sequence") == DEFAULT_SEQUENCE, timeout_s=10)


@pytest.mark.parametrize(
    ("doc", "words"),
    [
        (
            {"feasible": False, "ranked": [], "best_infeasible": {"sequence": "H1"}},
            "closest was H1",
        ),
        ({"arm": "H1"}, "expected the JSON of `moirs design --json`"),
    ],
)
def test_a_design_report_with_nothing_to_plug_is_a_usage_error(
    tmp_path: Path, doc: dict, words: str
) -> None:
    path = tmp_path / "design.json"
    path.write_text(json.dumps(doc))
    out = run_moirs("plug", "--from", str(path), "--connect", "tcp/127.0.0.1:9")
    assert out.returncode == 2 and words in out.stderr and out.stderr.count("\n") == 1
