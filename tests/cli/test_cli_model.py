"""The model commands as a user runs them: real subprocesses, exit codes, stderr."""

from __future__ import annotations

from pathlib import Path

import pinocchio as pin

from tests.conftest import run_moirs


def test_urdf_to_stdout_loads_in_pinocchio() -> None:
    out = run_moirs("urdf", "H1-H4(pivot=90)-L4")
    assert out.returncode == 0, out.stderr
    model = pin.buildModelFromXML(out.stdout)
    assert model.nq == 3 and model.name == "mod3_arm"


def test_urdf_to_file_with_name_and_grid_warning(tmp_path: Path) -> None:
    target = tmp_path / "farm.urdf"
    out = run_moirs("urdf", "H1-L3(pivot=90,port=45)-L1", "-o", str(target), "--name", "farm")
    assert out.returncode == 0, out.stderr
    assert 'robot name="mod3_farm"' in target.read_text()
    assert "port=45° is off the 30° grid by 15°" in out.stderr


def test_bad_sequence_exits_2_with_one_line() -> None:
    out = run_moirs("urdf", "H5")
    assert out.returncode == 2
    assert out.stdout == ""
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and "unit type 5 in token 1 'H5': expected 1-4" in lines[0]


def test_rule_violation_exits_2_unless_no_rules() -> None:
    out = run_moirs("urdf", "L1-L4-L1")
    assert out.returncode == 2 and "rule 1" in out.stderr
    out = run_moirs("urdf", "L1-L4-L1", "--no-rules")
    assert out.returncode == 0 and "warning: rule 1" in out.stderr


def test_bad_flag_exits_2_with_one_line() -> None:
    out = run_moirs("urdf", "H1-L1", "--bogus")
    assert out.returncode == 2 and len(out.stderr.strip().splitlines()) == 1
