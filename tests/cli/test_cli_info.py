"""``moirs info`` and ``moirs dh2seq`` as a user runs them: subprocesses, exit codes, schemas."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from common.fabric.messages import ModelInfo
from common.fabric.validation import validate
from tests.conftest import run_moirs

TABLE_B = """a,alpha,d,theta
0,-1.5707963267948966,0.148,0
0.3,2.36,0,0
0.3,2.36,0,0
0,-1.5707963267948966,0.148,0
0,-1.5707963267948966,0.148,0
0,0,0.075,0
"""


def test_info_json_follows_both_schemas_and_payload_changes_margins() -> None:
    bare = run_moirs("info", "H1-H4(pivot=90)-L4", "--json")
    loaded = run_moirs("info", "H1-H4(pivot=90)-L4", "--json", "--payload", "1.0")
    assert bare.returncode == 0 == loaded.returncode, bare.stderr + loaded.stderr
    a, b = json.loads(bare.stdout), json.loads(loaded.stdout)
    validate("model_info_full", a)
    ModelInfo.from_json(bare.stdout.encode())  # the model/info message contract
    assert a["dof"] == 3 and b["payload_kg"] == 1.0
    worst = [m["worst_torque_nm"] for m in a["static_torque_margins"]]
    worst_loaded = [m["worst_torque_nm"] for m in b["static_torque_margins"]]
    assert worst_loaded[1] > worst[1] > 0
    assert a["max_payload_kg"] == pytest.approx(b["max_payload_kg"])  # a property of the arm


def test_info_text_shows_table_margins_and_warnings() -> None:
    out = run_moirs("info", "H1-L1-L1-L1-L1", "--no-rules", "--samples", "200")
    assert out.returncode == 0, out.stderr
    for needle in ("dof       5", "standard DH", "static torque margins", "BROKEN (4/3)", "rule 3"):
        assert needle in out.stdout
    assert "epsilon rule forbids" in out.stdout


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (("info", "H5"), "unit type 5"),
        (("info", "H1-L1", "--payload", "-2"), "payload '-2'"),
        (("info", "H1-L1", "--payload", "nan"), "payload 'nan'"),
        (("info", "L1-H1"), "rule 1"),
        (("info", "H1-L1", "--samples", "0"), "samples '0'"),
    ],
)
def test_info_bad_input_exits_2_with_one_line(args: tuple[str, ...], needle: str) -> None:
    out = run_moirs(*args)
    assert out.returncode == 2 and out.stdout == ""
    assert len(out.stderr.strip().splitlines()) == 1 and needle in out.stderr


def test_dh2seq_text_and_json(tmp_path: Path) -> None:
    path = tmp_path / "b.csv"
    path.write_text(TABLE_B)
    text = run_moirs("dh2seq", str(path))
    assert text.returncode == 0, text.stderr
    assert (
        text.stdout.startswith("sequence  H1-H4(pivot=90") and "max joint residual" in text.stdout
    )
    exact = run_moirs("dh2seq", str(path), "--json", "--continuous")
    doc = json.loads(exact.stdout)
    validate("dh2seq", doc)
    assert doc["mode"] == "continuous" and doc["max_error"]["alpha"] < 1e-9
    assert doc["max_error"]["a"] == pytest.approx(0.08)  # the fixed link, reported
    assert any("off the 30° grid" in w for w in doc["warnings"])


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ("a,alpha,d\n1,2,3\n", "expected the columns a,alpha,d,theta"),
        ("", "is empty"),
        ("a,alpha,d,theta\n0,nan,0,0\n", "finite"),
        ("a,alpha,d,theta\n" + "0.2,0,0,0\n" * 7, "at most 6 joints"),
    ],
)
def test_dh2seq_bad_file_exits_2_with_one_line(tmp_path: Path, text: str, needle: str) -> None:
    path = tmp_path / "bad.csv"
    path.write_text(text)
    out = run_moirs("dh2seq", str(path))
    assert out.returncode == 2 and out.stdout == ""
    assert len(out.stderr.strip().splitlines()) == 1 and needle in out.stderr


def test_dh2seq_missing_file_exits_2(tmp_path: Path) -> None:
    out = run_moirs("dh2seq", str(tmp_path / "none.csv"))
    assert out.returncode == 2 and "No such file" in out.stderr
