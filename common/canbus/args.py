"""The ``--can-interface``/``--can-channel`` flags of every program that touches CAN (design.md §5).

The default is our ``zenoh`` interface on ``moirs/{robot}/can``; for hardware use
``--can-interface socketcan --can-channel can0``. ``udp_multicast`` is refused: it sends off
the machine, and our machines may send only to loopback.
"""

from __future__ import annotations

import argparse
from collections.abc import Iterable
from typing import Any

import can
import zenoh

from common.canbus.functions import filters_for
from common.fabric import keys
from common.fabric.exceptions import CanProtocolError

__all__ = ["FORBIDDEN_INTERFACES", "add_can_arguments", "open_can_bus"]

FORBIDDEN_INTERFACES = frozenset({"udp_multicast"})


def _interface(value: str) -> str:
    if value in FORBIDDEN_INTERFACES:
        raise argparse.ArgumentTypeError(
            f"CAN interface {value!r} sends multicast off the machine; use 'zenoh' instead"
        )
    return value


def add_can_arguments(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("CAN")
    group.add_argument(
        "--can-interface",
        type=_interface,
        default="zenoh",
        metavar="NAME",
        help="python-can interface name (default: zenoh; e.g. socketcan, virtual)",
    )
    group.add_argument(
        "--can-channel",
        default=None,
        metavar="CHANNEL",
        help="python-can channel (default for zenoh: moirs/{robot}/can)",
    )


def open_can_bus(
    args: argparse.Namespace,
    session: zenoh.Session | None = None,
    *,
    functions: Iterable[str] | None = None,
) -> can.BusABC:
    """The bus the flags name; the ``zenoh`` interface shares ``session`` when given.

    ``functions`` (of :mod:`common.canbus.functions`, e.g. ``("nmt", "sdo")``): receive only
    those frames, by python-can filters (the kernel's on socketcan; on ``zenoh`` the other
    functions' keys are not even subscribed to). Default: every frame."""
    interface = _interface(args.can_interface)
    channel = args.can_channel or (keys.can(args.robot) if interface == "zenoh" else None)
    kwargs: dict[str, Any] = {}
    if functions is not None:
        kwargs["can_filters"] = filters_for(*functions)
    if interface == "zenoh" and session is not None:
        # a service has one bus on its session: nothing local to hear on the channel
        kwargs.update(zenoh_session=session, local_buses=False)
    try:
        return can.Bus(interface=interface, channel=channel, **kwargs)
    except (can.CanError, ValueError, ImportError, OSError) as exc:
        raise CanProtocolError(
            f"cannot open CAN interface {interface!r} channel {channel!r}: {exc}"
        ) from None
