"""Zenoh configuration from the shared command-line flags (design.md §5).

Every moirs service and tool takes the same flags, as the zenoh-python examples do:
``--mode``, ``--connect``, ``--listen`` and ``--config``, plus ``--robot``. The order of
precedence is: the file named by ``--config``, else the file named by the ``ZENOH_CONFIG``
environment variable, else the Zenoh defaults; then moirs' defaults for whatever the file
leaves unset; then the flags.

moirs' defaults differ from Zenoh's on purpose:

- client mode, connecting to ``tcp/127.0.0.1:7447``, where ``moirs up`` runs its router;
- multicast scouting **off**, because our machines may send only to loopback. A config file
  that sets ``scouting/multicast/enabled`` explicitly is obeyed.

For tests and ``moirs up``, :func:`start_router` runs a Zenoh router inside the process on a
free loopback port.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import zenoh

from common.fabric.closing import Closing
from common.fabric.exceptions import MoirsError
from common.fabric.keys import DEFAULT_ROBOT, validate_robot

__all__ = [
    "DEFAULT_CONNECT",
    "MODES",
    "ZENOH_CONFIG_ENV",
    "Router",
    "ZenohConfigError",
    "add_zenoh_arguments",
    "apply_settings",
    "free_tcp_port",
    "get_setting",
    "make_config",
    "open_session",
    "start_router",
    "zenoh_config_from_args",
]

DEFAULT_CONNECT = "tcp/127.0.0.1:7447"
MODES = ("peer", "client", "router")
ZENOH_CONFIG_ENV = "ZENOH_CONFIG"
#: environment default for ``--robot``, so a container can be configured without flags
ROBOT_ENV = "MOIRS_ROBOT"


class ZenohConfigError(MoirsError, ValueError):
    """A Zenoh configuration file or flag value is unusable."""


def _robot_arg(value: str) -> str:
    try:
        return validate_robot(value)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def add_zenoh_arguments(parser: argparse.ArgumentParser) -> None:
    """Add ``--robot``, ``--mode``, ``--connect``, ``--listen`` and ``--config`` to ``parser``."""
    group = parser.add_argument_group("Zenoh")
    group.add_argument(
        "--robot",
        type=_robot_arg,
        default=os.environ.get(ROBOT_ENV, DEFAULT_ROBOT),
        metavar="NAME",
        help=f"robot name, the second chunk of every key (default: ${ROBOT_ENV} or "
        f"{DEFAULT_ROBOT!r})",
    )
    group.add_argument(
        "--mode",
        "-m",
        choices=MODES,
        default=None,
        help="Zenoh session mode (default: client, unless the config file says otherwise)",
    )
    group.add_argument(
        "--connect",
        "-e",
        action="append",
        default=None,
        metavar="ENDPOINT",
        help=f"endpoint to connect to, repeatable (default: {DEFAULT_CONNECT})",
    )
    group.add_argument(
        "--listen",
        "-l",
        action="append",
        default=None,
        metavar="ENDPOINT",
        help="endpoint to listen on, repeatable",
    )
    group.add_argument(
        "--config",
        "-c",
        default=None,
        metavar="FILE",
        help=f"Zenoh JSON5/YAML config file (default: ${ZENOH_CONFIG_ENV}, if set)",
    )


def _load_file(path: str | os.PathLike[str]) -> zenoh.Config:
    if not Path(path).is_file():
        raise ZenohConfigError(f"Zenoh config file {str(path)!r} does not exist")
    try:
        return zenoh.Config.from_file(str(path))
    except zenoh.ZError as exc:
        raise ZenohConfigError(f"Zenoh config file {str(path)!r} is invalid: {exc}") from None


def _insert(conf: zenoh.Config, key: str, value: Any) -> None:
    try:
        conf.insert_json5(key, json.dumps(value))
    except zenoh.ZError as exc:
        raise ZenohConfigError(f"bad Zenoh setting {key}={value!r}: {exc}") from None


def get_setting(conf: zenoh.Config, key: str) -> Any:
    """The value of ``key`` in ``conf``, None where unset (``key`` like ``"mode"``)."""
    return json.loads(conf.get_json(key))


def _is_unset(conf: zenoh.Config, key: str) -> bool:
    # get_json gives null for a key the file did not set, and the set value otherwise:
    # that is how we tell "the user turned multicast on" from Zenoh's own default.
    return get_setting(conf, key) in (None, [])


def make_config(
    mode: str | None = None,
    connect: Sequence[str] | None = None,
    listen: Sequence[str] | None = None,
    config_file: str | os.PathLike[str] | None = None,
    *,
    use_env: bool = False,
) -> zenoh.Config:
    """Build a Zenoh config with moirs' defaults; each given argument overrides the file.

    ``config_file`` (or, with ``use_env``, the file in ``$ZENOH_CONFIG``) is read first.
    Keys the file leaves unset get moirs' defaults: ``mode`` client, ``connect`` to
    ``tcp/127.0.0.1:7447`` (not for a router), multicast scouting off.
    """
    if mode is not None and mode not in MODES:
        raise ZenohConfigError(f"Zenoh mode {mode!r} is not one of {', '.join(MODES)}")
    if config_file is None and use_env:
        config_file = os.environ.get(ZENOH_CONFIG_ENV) or None
    conf = _load_file(config_file) if config_file is not None else zenoh.Config()

    if mode is not None:
        _insert(conf, "mode", mode)
    elif _is_unset(conf, "mode"):
        _insert(conf, "mode", "client")
    effective_mode = get_setting(conf, "mode")

    if connect is not None:
        _insert(conf, "connect/endpoints", list(connect))
    elif _is_unset(conf, "connect/endpoints") and effective_mode != "router":
        _insert(conf, "connect/endpoints", [DEFAULT_CONNECT])
    if listen is not None:
        _insert(conf, "listen/endpoints", list(listen))
    if _is_unset(conf, "scouting/multicast/enabled"):
        _insert(conf, "scouting/multicast/enabled", False)
    return conf


def zenoh_config_from_args(args: argparse.Namespace) -> zenoh.Config:
    """The Zenoh config for parsed shared flags (see :func:`add_zenoh_arguments`)."""
    return make_config(
        mode=getattr(args, "mode", None),
        connect=getattr(args, "connect", None),
        listen=getattr(args, "listen", None),
        config_file=getattr(args, "config", None),
        use_env=True,
    )


def free_tcp_port(host: str = "127.0.0.1") -> int:
    """A TCP port that was free on ``host`` a moment ago (the OS picks it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind((host, 0))
        return int(sock.getsockname()[1])


@dataclass
class Router(Closing):
    """A Zenoh router running in this process; close it (or use ``with``) to stop it."""

    session: zenoh.Session
    endpoint: str

    def client_config(self, mode: str = "client") -> zenoh.Config:
        """A config for a session that connects to this router."""
        return make_config(mode=mode, connect=[self.endpoint])

    def close(self) -> None:
        if not self.session.is_closed():
            self.session.close()


def open_session(conf: zenoh.Config, timeout_s: float = 10.0) -> zenoh.Session:
    """``zenoh.open`` that waits for the router to come up.

    A client-mode session fails at once when no router listens yet, as happens right after
    ``moirs up`` or a container starts; this retries until ``timeout_s``.
    """
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            return zenoh.open(conf)
        except zenoh.ZError as exc:
            if time.monotonic() >= deadline:
                raise ZenohConfigError(
                    f"no Zenoh router reachable within {timeout_s} s: {exc}"
                ) from exc
            time.sleep(0.1)


def apply_settings(conf: zenoh.Config, settings: Mapping[str, Any]) -> zenoh.Config:
    """Insert each ``key -> value`` (e.g. TLS and ACL settings of :mod:`.certs`) into ``conf``."""
    for key, value in settings.items():
        _insert(conf, key, value)
    return conf


def start_router(
    port: int | None = None,
    host: str = "127.0.0.1",
    attempts: int = 5,
    *,
    scheme: str = "tcp",
    settings: Mapping[str, Any] | None = None,
) -> Router:
    """Start an in-process Zenoh router listening on ``{scheme}/{host}:{port}``.

    With ``port=None`` a free port is picked; since another process may take it between the
    pick and the bind, a failed bind is retried with a new port. ``settings`` are applied
    last: secure mode passes TLS certificates and the ACL here (scheme ``tls``).
    """
    last_error: Exception | None = None
    for _ in range(attempts if port is None else 1):
        chosen = free_tcp_port(host) if port is None else port
        endpoint = f"{scheme}/{host}:{chosen}"
        conf = make_config(mode="router", listen=[endpoint], connect=[])
        apply_settings(conf, settings or {})
        try:
            return Router(session=zenoh.open(conf), endpoint=endpoint)
        except zenoh.ZError as exc:
            last_error = exc
            time.sleep(0.05)
    raise ZenohConfigError(f"could not start a Zenoh router on {host}: {last_error}")
