"""Every Zenoh key expression of design.md §3, built in one place from the robot name.

Nothing else in moirs writes a ``"moirs/..."`` literal: a service asks this module, so a
renamed key is one edit and a typo is an ``AttributeError`` rather than silence.
This module imports no Zenoh, so light tools may use it.
"""

from __future__ import annotations

__all__ = [
    "DEFAULT_ROBOT",
    "ROOT",
    "alive",
    "alive_all",
    "all_robots",
    "bus_accepted",
    "bus_joint_states",
    "bus_status",
    "bus_stop",
    "bus_trajectory",
    "can",
    "can_function",
    "discovery_sequence",
    "model_all",
    "model_info",
    "model_limits",
    "model_srdf",
    "model_urdf",
    "module_token",
    "modules_all",
    "planner_plan",
    "prefix",
    "robot_all",
    "scene",
    "service_status",
    "service_status_all",
    "sim_plug",
    "sim_unplug",
    "split",
    "validate_chunk",
    "validate_robot",
]

ROOT = "moirs"
DEFAULT_ROBOT = "arm"
# Characters with a meaning in key expressions or selectors: '*' and '$*' are wildcards,
# '/' separates chunks, '#' and '?' are reserved by Zenoh (and '?' starts a selector's
# parameters), so none of them may be part of a single chunk.
_FORBIDDEN = frozenset("*$/#?")


def validate_chunk(value: str, what: str) -> str:
    """Return ``value`` if it is a usable single key chunk, else raise ``ValueError``."""
    if not isinstance(value, str):
        raise ValueError(f"{what} must be a string, got {type(value).__name__} {value!r}")
    if not value:
        raise ValueError(f"{what} must not be empty")
    bad = sorted(set(value) & _FORBIDDEN)
    if bad:
        raise ValueError(
            f"{what} {value!r} is not a single Zenoh key chunk: it contains "
            f"{' '.join(repr(c) for c in bad)} (none of * $ / # ? is allowed)"
        )
    if value != value.strip() or any(c.isspace() for c in value):
        raise ValueError(f"{what} {value!r} must not contain white space")
    return value


def validate_robot(robot: str) -> str:
    """Return ``robot`` if it is a valid robot name (one key chunk), else raise ``ValueError``."""
    return validate_chunk(robot, "robot name")


def prefix(robot: str = DEFAULT_ROBOT) -> str:
    """``moirs/{robot}``."""
    return f"{ROOT}/{validate_robot(robot)}"


def _key(robot: str, suffix: str) -> str:
    return f"{prefix(robot)}/{suffix}"


def all_robots() -> str:
    """``moirs/**``: everything of every robot."""
    return f"{ROOT}/**"


def robot_all(robot: str = DEFAULT_ROBOT) -> str:
    """``moirs/{robot}/**``: everything of one robot."""
    return _key(robot, "**")


def discovery_sequence(robot: str = DEFAULT_ROBOT) -> str:
    return _key(robot, "discovery/sequence")


def model_urdf(robot: str = DEFAULT_ROBOT) -> str:
    return _key(robot, "model/urdf")


def model_srdf(robot: str = DEFAULT_ROBOT) -> str:
    return _key(robot, "model/srdf")


def model_info(robot: str = DEFAULT_ROBOT) -> str:
    return _key(robot, "model/info")


def model_limits(robot: str = DEFAULT_ROBOT) -> str:
    """The limits and controller file (YAML) of the current model; an addition to design.md."""
    return _key(robot, "model/limits")


def model_all(robot: str = DEFAULT_ROBOT) -> str:
    """Every key of the current model, answered from one snapshot by modelgen."""
    return _key(robot, "model/*")


def scene(robot: str = DEFAULT_ROBOT) -> str:
    return _key(robot, "scene")


def planner_plan(robot: str = DEFAULT_ROBOT) -> str:
    return _key(robot, "planner/plan")


def bus_trajectory(robot: str = DEFAULT_ROBOT) -> str:
    return _key(robot, "bus/trajectory")


def bus_accepted(robot: str = DEFAULT_ROBOT) -> str:
    """Each trajectory the bus accepted, put or query, as it was sent (a record: a query is
    seen by its owner alone, so neither the recorder nor the viewer would see it)."""
    return _key(robot, "bus/accepted")


def bus_stop(robot: str = DEFAULT_ROBOT) -> str:
    return _key(robot, "bus/stop")


def bus_joint_states(robot: str = DEFAULT_ROBOT) -> str:
    return _key(robot, "bus/joint_states")


def bus_status(robot: str = DEFAULT_ROBOT) -> str:
    return _key(robot, "bus/status")


def sim_plug(robot: str = DEFAULT_ROBOT) -> str:
    return _key(robot, "sim/plug")


def sim_unplug(robot: str = DEFAULT_ROBOT) -> str:
    return _key(robot, "sim/unplug")


def service_status(robot: str, service: str) -> str:
    """``moirs/{robot}/status/{service}``: one service's state on the current model."""
    return _key(robot, f"status/{validate_chunk(service, 'service name')}")


def service_status_all(robot: str = DEFAULT_ROBOT) -> str:
    """``moirs/{robot}/status/*``: every service's state on the current model."""
    return _key(robot, "status/*")


def can(robot: str = DEFAULT_ROBOT) -> str:
    """``moirs/{robot}/can``: CAN frames of the simulated bus, carried over Zenoh."""
    return _key(robot, "can")


def can_function(robot: str = DEFAULT_ROBOT, function: str = "*") -> str:
    """``moirs/{robot}/can/{function}``: one CANopen function's frames (docs/can-protocol.md)."""
    return _key(robot, f"can/{function}")


def alive(robot: str, service: str) -> str:
    """``moirs/{robot}/alive/{service}``: liveliness token of one service."""
    return _key(robot, f"alive/{validate_chunk(service, 'service name')}")


def alive_all(robot: str = DEFAULT_ROBOT) -> str:
    """``moirs/{robot}/alive/*``: every service's liveliness token."""
    return _key(robot, "alive/*")


def module_token(robot: str, position: int) -> str:
    """``moirs/{robot}/modules/{position}``: liveliness token of a detected module (1-based)."""
    if isinstance(position, bool) or not isinstance(position, int) or position < 1:
        raise ValueError(f"module position must be an integer >= 1, got {position!r}")
    return _key(robot, f"modules/{position}")


def modules_all(robot: str = DEFAULT_ROBOT) -> str:
    """``moirs/{robot}/modules/*``: every detected module's liveliness token."""
    return _key(robot, "modules/*")


def split(key: str) -> tuple[str, str] | None:
    """``(robot, suffix)`` of a concrete moirs key, e.g. ``("arm", "bus/status")``, else None."""
    parts = key.split("/", 2)
    if len(parts) != 3 or parts[0] != ROOT or not parts[1] or not parts[2]:
        return None
    return parts[1], parts[2]
