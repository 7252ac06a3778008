"""``moirs planner``: run the planner service."""

from __future__ import annotations

import argparse

from common.fabric.service import service_cli
from services.planner import service
from services.planner.warm import warm_up

__all__ = ["add_arguments", "prepare", "run"]

add_arguments, run = service_cli(service.main, service.add_arguments)


def prepare(_args: argparse.Namespace) -> None:
    """What a warm spare does before its turn (moirs.standby): load the compiled loops."""
    warm_up()
