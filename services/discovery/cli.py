"""``moirs discovery``: enumerate the CAN chain and publish its sequence."""

from common.fabric.service import service_cli
from services.discovery import service

__all__ = ["add_arguments", "run"]

add_arguments, run = service_cli(service.main, service.add_arguments)
