"""``moirs actuator-bus``: stream trajectories to the CiA 402 drives, publish joint states."""

from common.fabric.service import service_cli
from services.actuator_bus import service

__all__ = ["add_arguments", "run"]

add_arguments, run = service_cli(service.main, service.add_arguments)
