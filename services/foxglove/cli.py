"""``moirs foxglove``: serve the live system over Foxglove's WebSocket protocol."""

from common.fabric.service import service_cli
from services.foxglove import service

__all__ = ["add_arguments", "run"]

add_arguments, run = service_cli(service.main, service.add_arguments)
