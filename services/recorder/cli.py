"""``moirs record``: record ``moirs/ROBOT/**`` to MCAP, or ``--recover IN OUT`` a cut-off file."""

from __future__ import annotations

import argparse

from common.fabric.service import service_cli
from services.recorder import record

__all__ = ["add_arguments", "prepare", "run"]

add_arguments, _run_service = service_cli(record.main, record.add_arguments)


def run(args: argparse.Namespace) -> int:
    if args.recover:
        from services.recorder.recover import recover

        source, target = args.recover
        stats = recover(source, target, force=args.force)
        state = (
            f"input was cut off ({stats.truncated})" if stats.truncated else "input was complete"
        )
        print(
            f"recovered {stats.messages} messages on {stats.channels} channels into {target}; "
            f"{state}"
        )
        return 0
    return _run_service(args)


def prepare(_args: argparse.Namespace) -> None:
    """What a warm spare does before its turn (moirs.standby): import the URDF parser, which
    the first URDF needs at once (services/ros2_bridge/frames.py imports it lazily)."""
    import yourdfpy  # noqa: F401
