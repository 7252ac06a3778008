"""``moirs modelgen``: run the model-generation service."""

from common.fabric.service import service_cli
from services.modelgen import service

__all__ = ["add_arguments", "run"]

add_arguments, run = service_cli(service.main, service.add_arguments)
