"""``moirs export --moveit``: every file of the MoveIt 2 config package parses and agrees."""

from __future__ import annotations

import ast
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Any

import pytest
import yaml
import zenoh

from common.fabric import keys
from common.model.limits import limits_to_yaml
from services.ros2_bridge import moveit
from services.ros2_bridge.action import ACTION_NAME
from tests.conftest import run_moirs

SEQUENCE = "H1-L3(pivot=90,port=45)-L1"
JOINTS = ["joint_1", "joint_2", "joint_3"]


def _check_package(root: Path, joints: list[str]) -> None:
    name = root.joinpath("package.xml")
    package = ET.parse(name).getroot()
    robot = ET.parse(next(root.glob("config/*.urdf"))).getroot()
    robot_name = robot.get("name")
    assert package.get("format") == "3"
    assert package.findtext("name") == f"{robot_name}_moveit_config"
    assert "moveit_simple_controller_manager" in [d.text for d in package.iter("exec_depend")]
    moving = [j.get("name") for j in robot.iter("joint") if j.get("type") != "fixed"]
    assert moving == joints
    srdf = ET.parse(root / f"config/{robot_name}.srdf").getroot()
    assert srdf.get("name") == robot_name
    (group,) = [g for g in srdf.iter("group") if g.find("chain") is not None]
    setup = yaml.safe_load((root / ".setup_assistant").read_text())["moveit_setup_assistant_config"]
    assert setup["urdf"]["relative_path"] == f"config/{robot_name}.urdf"
    assert (root / setup["srdf"]["relative_path"]).is_file()
    kinematics = yaml.safe_load((root / "config/kinematics.yaml").read_text())
    assert list(kinematics) == [group.get("name")]
    assert kinematics[group.get("name")]["kinematics_solver"].startswith("kdl_kinematics_plugin")
    limits = yaml.safe_load((root / "config/joint_limits.yaml").read_text())
    assert list(limits["joint_limits"]) == joints
    urdf_velocity = {
        j.get("name"): float(j.find("limit").get("velocity"))  # type: ignore[union-attr]
        for j in robot.iter("joint")
        if j.get("type") != "fixed"
    }
    for joint, entry in limits["joint_limits"].items():
        assert entry["has_velocity_limits"] and entry["max_velocity"] > 0
        assert entry["max_velocity"] == pytest.approx(urdf_velocity[joint])
        assert entry["max_acceleration"] > 0
    controllers = yaml.safe_load((root / "config/moveit_controllers.yaml").read_text())
    assert controllers["moveit_controller_manager"].startswith("moveit_simple_controller_manager")
    manager = controllers["moveit_simple_controller_manager"]
    (controller,) = manager["controller_names"]
    entry = manager[controller]
    assert entry["type"] == "FollowJointTrajectory" and entry["joints"] == joints
    # MoveIt's simple controller manager calls the action /<controller>/<action_ns>
    assert f"/{controller}/{entry['action_ns']}" == ACTION_NAME
    initial = yaml.safe_load((root / "config/initial_positions.yaml").read_text())
    home = {
        j.get("name"): float(j.get("value", "nan"))
        for s in srdf.iter("group_state")
        if s.get("name") == "home"
        for j in s.iter("joint")
    }
    assert initial["initial_positions"] == home and list(home) == joints
    for launch in root.glob("launch/*.launch.py"):
        tree = ast.parse(launch.read_text())
        assert "generate_launch_description" in [
            f.name for f in tree.body if isinstance(f, ast.FunctionDef)
        ]
        assert f'package_name="{robot_name}_moveit_config"' in launch.read_text()


def test_export_moveit_of_a_sequence_writes_a_package_that_parses(
    tmp_path: Path, subprocess_env: dict[str, str]
) -> None:
    out = tmp_path / "pkg"
    result = run_moirs("export", "--moveit", str(out), "--sequence", SEQUENCE, env=subprocess_env)
    assert result.returncode == 0, result.stderr
    assert "mod3_arm_moveit_config" in result.stdout
    _check_package(out, JOINTS)
    again = run_moirs("export", "--moveit", str(out), "--sequence", SEQUENCE, env=subprocess_env)
    assert again.returncode == 2 and "not empty" in again.stderr


def test_the_package_of_a_running_system_is_the_package_of_its_sequence(
    zenoh_session: Any, tmp_path: Path
) -> None:
    expected = moveit.model_of_sequence(SEQUENCE)
    session = zenoh_session()
    texts = {
        keys.model_urdf(): expected.urdf,
        keys.model_srdf(): expected.srdf,
        keys.model_limits(): limits_to_yaml(expected.limits),
    }

    def answer(query: zenoh.Query) -> None:  # what modelgen's LatestValues answers
        key = str(query.key_expr)
        query.reply(key, texts[key].encode())

    queryables = [session.declare_queryable(key, answer) for key in texts]
    try:
        got = moveit.model_of_system(zenoh_session(), keys.DEFAULT_ROBOT)
    finally:
        for q in queryables:
            q.undeclare()
    assert moveit.package_files(got) == moveit.package_files(expected)
    moveit.write_package(got, tmp_path / "live")
    _check_package(tmp_path / "live", JOINTS)
    with pytest.raises(LookupError, match="modelgen"):
        moveit.model_of_system(zenoh_session(), "other", timeout_s=0.5)


def test_a_robot_name_that_is_no_ros_package_name_is_refused() -> None:
    with pytest.raises(ValueError, match="Arm-1"):
        moveit.package_name("Arm-1")
