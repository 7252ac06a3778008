"""``moirs planner``: run the planner service."""

from __future__ import annotations

from common.fabric.service import service_cli
from services.planner import service

__all__ = ["add_arguments", "run"]

add_arguments, run = service_cli(service.main, service.add_arguments)
