"""``moirs replay FILE [--rate R] [--topics GLOB]``."""

from common.fabric.service import service_cli
from services.recorder import replay

add_arguments, run = service_cli(replay.main, replay.add_arguments)
