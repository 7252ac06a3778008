"""``moirs export --moveit DIR``: a MoveIt 2 config package for a moirs arm.

The layout and keys are those MoveIt Setup Assistant writes for Jazzy (moveit2 ``jazzy``,
``moveit_setup_assistant``: ``moveit_setup_framework`` ``.setup_assistant`` and
``package.xml``; ``moveit_setup_core_plugins`` the SRDF, ``kinematics.yaml``,
``joint_limits.yaml``; ``moveit_setup_controllers`` ``moveit_controllers.yaml`` and
``initial_positions.yaml``; ``moveit_setup_app_plugins`` the launch files, which are
``moveit_configs_utils``' generators)::

    <robot>_moveit_config/
      package.xml  CMakeLists.txt  .setup_assistant
      config/<robot>.urdf  config/<robot>.srdf
      config/joint_limits.yaml  config/kinematics.yaml
      config/moveit_controllers.yaml  config/initial_positions.yaml
      launch/move_group.launch.py  launch/moveit_rviz.launch.py

The controller is the ROS 2 bridge's ``FollowJointTrajectory`` action: controller ``moirs``,
``action_ns: follow_joint_trajectory``, so MoveIt's simple controller manager sends goals to
``/moirs/follow_joint_trajectory`` (:data:`services.ros2_bridge.action.ACTION_NAME`). There is
no ros2_control: moirs' actuator bus is the controller, behind the bridge.
"""

from __future__ import annotations

import re
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import yaml
import zenoh

from common.model.limits import ArmLimits
from common.model.srdf import GROUP, HOME
from services.ros2_bridge.action import ACTION_NAME

__all__ = [
    "CONTROLLER",
    "MoveItModel",
    "model_of_sequence",
    "model_of_system",
    "package_files",
    "package_name",
    "write_package",
]

CONTROLLER, ACTION_NS = ACTION_NAME.strip("/").split("/")
#: Setup Assistant's defaults (joint_limits.yaml, kinematics.yaml)
DEFAULT_SCALING = 0.1
KDL = "kdl_kinematics_plugin/KDLKinematicsPlugin"
_PACKAGE_NAME = re.compile(r"^[a-z][a-z0-9_]*$")


@dataclass(frozen=True)
class MoveItModel:
    """What the package is made of: modelgen's URDF, SRDF and limits of one model."""

    robot_name: str
    urdf: str
    srdf: str
    limits: ArmLimits

    @property
    def joint_names(self) -> list[str]:
        return [j.name for j in self.limits.joints]


def package_name(robot_name: str) -> str:
    """``<robot>_moveit_config``, as Setup Assistant names it (REP 144 package name)."""
    name = f"{robot_name.lower()}_moveit_config"
    if not _PACKAGE_NAME.match(name):
        raise ValueError(
            f"robot name {robot_name!r} gives package name {name!r}: a ROS package name is "
            "lower-case letters, digits and underscores, starting with a letter"
        )
    return name


def _home(model: MoveItModel) -> dict[str, float]:
    """The SRDF's ``home`` state of the group (modelgen's power-up pose), by joint name."""
    root = ET.fromstring(model.srdf)
    for state in root.iter("group_state"):
        if state.get("name") == HOME and state.get("group") == GROUP:
            return {j.get("name", ""): float(j.get("value", "0")) for j in state.iter("joint")}
    return dict.fromkeys(model.joint_names, 0.0)


def _yaml(comment: str, doc: object) -> str:
    return comment + "\n" + yaml.safe_dump(doc, sort_keys=False)


def _package_xml(name: str, model: MoveItModel) -> str:
    depends = [
        "moveit_ros_move_group",
        "moveit_kinematics",
        "moveit_planners",
        "moveit_simple_controller_manager",
        "moveit_configs_utils",
        "moveit_ros_visualization",
        "rviz2",
        "rmw_zenoh_cpp",
    ]
    lines = [
        '<?xml version="1.0"?>',
        '<?xml-model href="http://download.ros.org/schema/package_format3.xsd" '
        'schematypens="http://www.w3.org/2001/XMLSchema"?>',
        '<package format="3">',
        f"  <name>{name}</name>",
        "  <version>0.3.0</version>",
        "  <description>",
        f"    MoveIt 2 configuration of the moirs arm {model.limits.sequence}"
        f" (model {model.limits.model_id}), written by moirs export --moveit",
        "  </description>",
        '  <maintainer email="moirs@example.invalid">moirs</maintainer>',
        "  <license>BSD-3-Clause</license>",
        "  <buildtool_depend>ament_cmake</buildtool_depend>",
        *(f"  <exec_depend>{d}</exec_depend>" for d in depends),
        "  <export>",
        "    <build_type>ament_cmake</build_type>",
        "  </export>",
        "</package>",
    ]
    return "\n".join(lines) + "\n"


def _cmake(name: str) -> str:
    return (
        "cmake_minimum_required(VERSION 3.22)\n"
        f"project({name})\n\n"
        "find_package(ament_cmake REQUIRED)\n\n"
        "install(DIRECTORY launch DESTINATION share/${PROJECT_NAME})\n"
        "install(DIRECTORY config DESTINATION share/${PROJECT_NAME})\n"
        "install(FILES .setup_assistant DESTINATION share/${PROJECT_NAME})\n\n"
        "ament_package()\n"
    )


def _launch(name: str, robot_name: str, generator: str) -> str:
    return (
        "from moveit_configs_utils import MoveItConfigsBuilder\n"
        f"from moveit_configs_utils.launches import {generator}\n\n\n"
        "def generate_launch_description():\n"
        "    moveit_config = MoveItConfigsBuilder(\n"
        f'        "{robot_name}", package_name="{name}"\n'
        "    ).to_moveit_configs()\n"
        f"    return {generator}(moveit_config)\n"
    )


def package_files(model: MoveItModel) -> dict[str, str]:
    """``{relative path: text}`` of the whole package."""
    name = package_name(model.robot_name)
    robot = model.robot_name
    joints = model.joint_names
    home = _home(model)
    limits = {
        j.name: {
            "has_velocity_limits": True,
            "max_velocity": j.velocity_rad_s,
            "has_acceleration_limits": True,
            "max_acceleration": j.acceleration_rad_s2,
        }
        for j in model.limits.joints
    }
    return {
        "package.xml": _package_xml(name, model),
        "CMakeLists.txt": _cmake(name),
        ".setup_assistant": yaml.safe_dump(
            {
                "moveit_setup_assistant_config": {
                    "urdf": {"package": name, "relative_path": f"config/{robot}.urdf"},
                    "srdf": {"relative_path": f"config/{robot}.srdf"},
                    "package_settings": {
                        "author_name": "moirs",
                        "author_email": "moirs@example.invalid",
                        "generated_timestamp": 0,
                    },
                    "control_xacro": {"command": [], "state": []},
                }
            },
            sort_keys=False,
        ),
        f"config/{robot}.urdf": model.urdf,
        f"config/{robot}.srdf": model.srdf,
        "config/joint_limits.yaml": _yaml(
            "# joint_limits.yaml allows the dynamics properties specified in the URDF to be "
            "overwritten or augmented as needed\n# moirs: the catalogue's limits, which the "
            "actuator bus checks every trajectory against",
            {
                "default_velocity_scaling_factor": DEFAULT_SCALING,
                "default_acceleration_scaling_factor": DEFAULT_SCALING,
                "joint_limits": limits,
            },
        ),
        "config/kinematics.yaml": yaml.safe_dump(
            {
                GROUP: {
                    "kinematics_solver": KDL,
                    "kinematics_solver_search_resolution": 0.005,
                    "kinematics_solver_timeout": 0.005,
                }
            },
            sort_keys=False,
        ),
        "config/moveit_controllers.yaml": _yaml(
            "# MoveIt uses this configuration for controller management\n# moirs: the ROS 2 "
            f"bridge's action {ACTION_NAME} (moirs up --ros2)",
            {
                "moveit_controller_manager": (
                    "moveit_simple_controller_manager/MoveItSimpleControllerManager"
                ),
                "moveit_simple_controller_manager": {
                    "controller_names": [CONTROLLER],
                    CONTROLLER: {
                        "type": "FollowJointTrajectory",
                        "action_ns": ACTION_NS,
                        "default": True,
                        "joints": joints,
                    },
                },
            },
        ),
        "config/initial_positions.yaml": _yaml(
            f"# Default initial positions for {robot}'s ros2_control fake system",
            {"initial_positions": {j: home.get(j, 0.0) for j in joints}},
        ),
        "launch/move_group.launch.py": _launch(name, robot, "generate_move_group_launch"),
        "launch/moveit_rviz.launch.py": _launch(name, robot, "generate_moveit_rviz_launch"),
    }


def write_package(model: MoveItModel, out_dir: Path) -> list[Path]:
    """Write the package into ``out_dir`` (created; it must not exist or be empty)."""
    if out_dir.exists() and any(out_dir.iterdir()):
        raise FileExistsError(f"{out_dir} exists and is not empty: give a new directory")
    written = []
    for relative, text in package_files(model).items():
        path = out_dir / relative
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
        written.append(path)
    return written


def model_of_sequence(text: str, robot: str = "arm") -> MoveItModel:
    """The model modelgen would publish for ``text`` (``moirs export --moveit --sequence``)."""
    from common.model.model import build_complete_model
    from common.model.sequence import parse_sequence

    model = build_complete_model(parse_sequence(text), name=robot)
    return MoveItModel(model.robot.model.name, model.urdf, model.srdf, model.limits)


def model_of_system(session: zenoh.Session, robot: str, timeout_s: float = 5.0) -> MoveItModel:
    """The model a running system is on: modelgen's ``model/urdf``, ``srdf`` and ``limits``."""
    from common.fabric import keys
    from common.model.limits import limits_from_yaml

    texts = {}
    for what, key in (
        ("urdf", keys.model_urdf(robot)),
        ("srdf", keys.model_srdf(robot)),
        ("limits", keys.model_limits(robot)),
    ):
        replies = [r.ok for r in session.get(key, timeout=timeout_s) if r.ok is not None]
        if not replies:
            raise LookupError(
                f"no model on {key} within {timeout_s:g} s: is modelgen running "
                "(`moirs up`), or give --sequence SEQ"
            )
        texts[what] = replies[0].payload.to_bytes().decode()
    name = ET.fromstring(texts["urdf"]).get("name", robot)
    return MoveItModel(name, texts["urdf"], texts["srdf"], limits_from_yaml(texts["limits"]))
