"""``moirs sim``: the simulated chain of joint modules as a process, on the zenoh CAN bus."""

from __future__ import annotations

import argparse

import zenoh

from common.canbus.args import add_can_arguments, open_can_bus
from common.fabric.cli_types import number
from common.fabric.exceptions import SequenceError
from common.fabric.service import Service, service_cli
from common.model.sequence import Sequence, parse_sequence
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


def _add_sim_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--sequence",
        type=_sequence,
        default=parse_sequence(DEFAULT_SEQUENCE),
        metavar="SEQ",
        help=f"the chain at power-up (default: {DEFAULT_SEQUENCE})",
    )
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
    with zenoh.open(conf) as session, Service(session, args.robot, "sim") as svc:
        bus = open_can_bus(args, session)
        twin = ArmTwin(payload_kg=args.payload_kg)  # the arm's dynamics behind the drives
        with (
            SimChain(
                bus,
                args.sequence,
                faults=faults,
                heartbeat_ms=args.heartbeat_ms,
                drive_factory=twin.drive_factory,
            ) as chain,
            twin,
        ):
            twin.bind(chain)
            SimControl(svc, chain)
            svc.log.info("simulating %s", args.sequence)
            svc.wait()
    return 0


add_arguments, run = service_cli(main, _add_sim_arguments)
