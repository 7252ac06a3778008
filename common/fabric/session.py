"""Opening a Zenoh session as a client command does: one clean line when the router is not there.

``zenoh.open`` in client mode raises ``zenoh.ZError: Unable to connect to any of [...]! at
/root/.cargo/...`` when nothing listens (issue 17). :func:`open_client` turns that into
:class:`RouterUnreachable`, which names the endpoint, suggests ``moirs up`` or ``--connect``, and
makes ``moirs`` exit with status 1 (a bad argument stays status 2); :func:`service_cli` (the
``run`` of every service, and of ``view``, ``record`` and ``replay``) does the same.
:func:`server_of` names the service behind a key, for the matching "no planner answered ..."
line of a query timeout.
"""

from __future__ import annotations

import argparse
import logging
from collections.abc import Callable

import zenoh

from common.fabric import keys
from common.fabric.exceptions import MoirsError
from common.fabric.zenoh_conf import add_zenoh_arguments, get_setting, zenoh_config_from_args

__all__ = ["RouterUnreachable", "open_client", "server_of", "service_cli", "zenoh_failure"]

#: key suffix -> the service that answers queries on it (``moirs up`` starts each)
_SERVERS = {
    "planner/plan": "planner",
    "scene": "planner",
    "discovery/sequence": "discovery",
    "bus/status": "actuator-bus",
}


class RouterUnreachable(MoirsError):
    """The Zenoh router could not be reached; ``moirs`` exits with :attr:`exit_status`."""

    exit_status = 1


def server_of(key: str) -> str:
    """The service that answers queries on ``key``, e.g. ``"planner"``; else ``"service"``."""
    parts = keys.split(key)
    if parts is None:
        return "service"
    suffix = parts[1]
    if suffix.startswith("model/"):
        return "modelgen"
    return _SERVERS.get(suffix, "service")


def zenoh_failure(conf: zenoh.Config, exc: zenoh.ZError) -> MoirsError:
    """The one-line error for a Zenoh failure at open: :class:`RouterUnreachable` if it is one."""
    endpoints = get_setting(conf, "connect/endpoints") or ["tcp/127.0.0.1:7447"]
    shown = ", ".join(str(e) for e in endpoints)
    text = str(exc).split(" at /", 1)[0].strip()  # drop the Rust source location
    if "connect" in text.lower():
        return RouterUnreachable(
            f"cannot reach the Zenoh router at {shown}: is the system running? "
            "(`moirs up` starts it; --connect ENDPOINT names another router)"
        )
    return MoirsError(f"Zenoh failed (connect endpoints {shown}): {text}")


def open_client(conf: zenoh.Config) -> zenoh.Session:
    """``zenoh.open(conf)``, raising :func:`zenoh_failure`'s one-line error instead of ZError."""
    try:
        return zenoh.open(conf)
    except zenoh.ZError as exc:
        raise zenoh_failure(conf, exc) from None


MainFunction = Callable[[zenoh.Config, argparse.Namespace], int | None]


def service_cli(
    main: MainFunction,
    add_extra_arguments: Callable[[argparse.ArgumentParser], None] | None = None,
) -> tuple[Callable[[argparse.ArgumentParser], None], Callable[[argparse.Namespace], int]]:
    """``(add_arguments, run)`` for a ``moirs`` command that runs ``main(conf, args)``."""

    def add_arguments(parser: argparse.ArgumentParser) -> None:
        if add_extra_arguments is not None:
            add_extra_arguments(parser)
        add_zenoh_arguments(parser)
        parser.add_argument(
            "--log-level",
            default="info",
            choices=["debug", "info", "warning", "error"],
            help="log level (default: info)",
        )

    def run(args: argparse.Namespace) -> int:
        logging.basicConfig(
            level=args.log_level.upper(),
            format="%(asctime)s %(name)s %(levelname)s %(message)s",
        )
        if args.log_level != "debug":
            # canopen logs every SDO transfer and NMT change at INFO: noise in a service log.
            logging.getLogger("canopen").setLevel(logging.WARNING)
        zenoh.init_log_from_env_or("error")
        conf = zenoh_config_from_args(args)
        try:
            return int(main(conf, args) or 0)
        except zenoh.ZError as exc:
            # Mostly "cannot connect": one line naming the endpoint, status 1, no traceback.
            raise zenoh_failure(conf, exc) from None

    return add_arguments, run
