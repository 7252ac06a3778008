"""``moirs ros2``: the ROS 2 bridge as a service."""

from common.fabric.service import service_cli
from services.ros2_bridge import service

__all__ = ["add_arguments", "run"]

add_arguments, run = service_cli(service.main, service.add_arguments)
