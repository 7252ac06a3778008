"""``moirs sim``: the simulated chain of joint modules as a process, on the zenoh CAN bus.

The arm powers up where it can physically be (q = 0, or its rest pose where q = 0
self-intersects: :mod:`simulator.twin`); ``--start Q1,Q2,...`` (``--deg``: in degrees)
powers it up at that pose instead.
"""

from __future__ import annotations

import argparse
import math

import zenoh

from common.canbus.args import add_can_arguments, open_can_bus
from common.fabric.cli_types import number
from common.fabric.exceptions import MoirsError, SequenceError
from common.fabric.service import Service, service_cli
from common.model.sequence import Sequence, format_sequence, parse_sequence
from simulator.chain import Faults, SimChain
from simulator.control import SimControl
from simulator.twin import ArmTwin

__all__ = ["DEFAULT_SEQUENCE", "add_arguments", "main", "run"]

#: the default 3-DoF farm-cell arm of ``moirs up``
DEFAULT_SEQUENCE = "H1-L3(pivot=90)-L3"


def _sequence(text: str) -> Sequence:
    try:
        return parse_sequence(text)
    except SequenceError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _angles(text: str) -> tuple[float, ...]:
    try:
        values = tuple(float(v) for v in text.replace(",", " ").split())
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"{text!r}: expected numbers separated by commas"
        ) from None
    if not values or not all(math.isfinite(v) for v in values):
        raise argparse.ArgumentTypeError(f"{text!r}: expected finite numbers")
    return values


def start_pose(args: argparse.Namespace) -> tuple[float, ...] | None:
    """``--start`` in radians, checked against the sequence's joints and limits (MoirsError)."""
    if args.start is None:
        return None
    from common.model.catalogue import default_catalogue

    q = tuple(math.radians(v) for v in args.start) if args.deg else tuple(args.start)
    units = args.sequence.units
    if len(q) != len(units):
        raise MoirsError(
            f"--start has {len(q)} angle(s): expected {len(units)}, one per joint of "
            f"{format_sequence(args.sequence)}"
        )
    actuators = default_catalogue().actuators
    for i, (value, unit) in enumerate(zip(q, units, strict=True), start=1):
        limit = actuators[unit.kind].position_limit_rad
        if abs(value) > limit:
            raise MoirsError(
                f"--start joint {i} = {value:.4f} rad: expected within ±{limit:.4f} rad "
                f"({math.degrees(limit):g}°)"
            )
    return q


def _add_sim_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--sequence",
        type=_sequence,
        default=parse_sequence(DEFAULT_SEQUENCE),
        metavar="SEQ",
        help=f"the chain at power-up (default: {DEFAULT_SEQUENCE})",
    )
    parser.add_argument(
        "--start",
        type=_angles,
        metavar="Q1,Q2,...",
        help="power the arm up at these joint angles, rad (default: q = 0 if the arm is clear "
        "of itself there, else its rest pose)",
    )
    parser.add_argument("--deg", action="store_true", help="--start in degrees")
    parser.add_argument(
        "--heartbeat-ms",
        type=number("heartbeat time", "ms", minimum=1, maximum=0xFFFF, integer=True),
        default=100,
        metavar="MS",
        help="producer heartbeat time of each module (default: 100)",
    )
    parser.add_argument(
        "--drop-rate",
        type=number("drop rate", minimum=0, maximum=1, exclusive_maximum=True),
        default=0.0,
        metavar="P",
        help="fault: drop each frame, either way, with probability P",
    )
    parser.add_argument(
        "--delay-ms",
        type=number("delay", "ms", minimum=0),
        default=0.0,
        metavar="MS",
        help="fault: delay each frame, either way, by MS",
    )
    parser.add_argument("--seed", type=int, default=None, help="seed of the drop decisions")
    parser.add_argument(
        "--payload-kg",
        type=number("payload", "kg", minimum=0),
        default=0.0,
        metavar="KG",
        help="a payload at the tool, in the arm's dynamics (default: 0)",
    )
    add_can_arguments(parser)


def main(conf: zenoh.Config, args: argparse.Namespace) -> int:
    faults = Faults(drop_rate=args.drop_rate, delay_s=args.delay_ms / 1000, seed=args.seed)
    start = start_pose(args)  # a bad --start fails here, before anything comes up
    with zenoh.open(conf) as session, Service(session, args.robot, "sim") as svc:
        bus = open_can_bus(args, session, functions=("nmt", "pdo", "sdo", "lss"))
        # The arm's dynamics behind the drives, powered up where it can physically be.
        twin = ArmTwin(payload_kg=args.payload_kg, start_q=start)
        chain = SimChain(
            bus,
            args.sequence,
            faults=faults,
            heartbeat_ms=args.heartbeat_ms,
            drive_factory=twin.drive_factory,
        )
        twin.bind(chain)
        # Commands are heard before the modules power up: a client that saw discovery's
        # sequence can plug at once (the declarations reach the router before the frames that
        # discovery enumerates, on the same link). Before, a plug put right after the first
        # sequence could find no subscriber and vanish.
        SimControl(svc, chain)
        with chain, twin:
            svc.log.info(
                "simulating %s, powered up at q = %s rad",
                args.sequence,
                [round(v, 4) for v in twin.power_ups[-1][1]] if twin.power_ups else [],
            )
            svc.wait()
    return 0


add_arguments, run = service_cli(main, _add_sim_arguments)
