"""Drive a whole ``moirs up`` system from a program: for tests, benchmarks and scripts.

::

    with UpProcess(log_dir, only=("sim", "discovery", "modelgen")) as up:
        model_id = up.wait_ready()                  # every service ready on the chain's model
        ack = up.plug("L1")                         # sim/plug as a query: accepted or refused
        up.wait_ready(model_id=ack.details["model_id"])

``moirs up`` runs as a real subprocess on a free loopback port, and :attr:`session` is a
plain Zenoh client of its router, as a user's own program would be. Commands go as queries
(:func:`common.fabric.service.command`), so a command that reached nobody, or was refused,
says so rather than vanishing; readiness is what the services say on their status keys
(:class:`common.fabric.readiness.StatusBoard`), not a sleep.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import zenoh

from common.fabric import keys
from common.fabric.closing import Closing
from common.fabric.messages import Ack, Message, Plug, Unplug
from common.fabric.readiness import StatusBoard
from common.fabric.service import command
from common.fabric.zenoh_conf import apply_settings, free_tcp_port, make_config, open_session
from moirs.commands.up import SERVICES
from moirs.commands.up_story import SILENT_S, STATUS_NAME

__all__ = ["CommandRefused", "UpProcess", "get_bytes", "wait_info"]


class CommandRefused(RuntimeError):
    """A command's owner answered ``refused``; ``ack`` is its answer."""

    def __init__(self, key: str, ack: Ack) -> None:
        super().__init__(f"{key}: refused: {ack.reason}")
        self.ack = ack


Info = dict[str, Any]


def get_bytes(session: zenoh.Session, key: str, timeout_s: float = 2.0) -> bytes | None:
    """The payload of the first good reply on ``key``, or None."""
    for reply in session.get(key, timeout=timeout_s):
        if reply.ok is not None:
            return bytes(reply.ok.payload.to_bytes())
    return None


def wait_info(
    session: zenoh.Session,
    predicate: Callable[[Info], bool],
    timeout_s: float = 60.0,
    robot: str = keys.DEFAULT_ROBOT,
) -> Info:
    """Poll ``model/info`` until ``predicate(info)``; raise TimeoutError naming the wait."""
    deadline = time.monotonic() + timeout_s
    last: Info | None = None
    while time.monotonic() < deadline:
        data = get_bytes(session, keys.model_info(robot), timeout_s=1.0)
        if data is not None:
            last = json.loads(data)
            if last is not None and predicate(last):
                return last
        time.sleep(0.05)
    seen = f"; last info was {last.get('sequence')!r}" if last else ""
    raise TimeoutError(f"no matching model/info within {timeout_s} s{seen}")


class UpProcess(Closing):
    """``moirs up`` as a subprocess plus a client session on its router."""

    def __init__(
        self,
        log_dir: Path,
        *,
        only: Iterable[str] = (),
        record: Path | None = None,
        extra: Iterable[str] = (),
        capture: bool = False,
        secure: Path | None = None,
        role: str = "operator",
        cells: Iterable[tuple[str, str]] = (),
    ) -> None:
        """``secure``: a ``moirs certs`` directory: mTLS and the ACL, and :attr:`session`
        connects with ``role``'s certificate (:meth:`client_config` for other roles).
        ``cells``: (robot, sequence) pairs, a fleet (``--cell``); the first is :attr:`robot`,
        and each method that takes ``robot`` works on any of them."""
        self.secure = secure
        cells = list(cells)
        #: every robot this ``moirs up`` serves; :attr:`robot` is the default of each method
        self.robots = [name for name, _ in cells] or [keys.DEFAULT_ROBOT]
        self.robot = self.robots[0]
        self._boards: dict[str, StatusBoard] = {}
        started = [*(only or SERVICES), *(["record"] if record is not None else [])]
        #: the status names of the services this ``moirs up`` runs
        self.services = [STATUS_NAME.get(name, name) for name in started]
        scheme = "tls" if secure is not None else "tcp"
        self.endpoint = f"{scheme}/127.0.0.1:{free_tcp_port()}"
        argv = [sys.executable, "-m", "moirs", "up", "--listen", self.endpoint]
        if secure is not None:
            argv += ["--secure", str(secure)]
        argv += ["--log-dir", str(log_dir)]
        argv += ["--record", str(record)] if record is not None else ["--no-record"]
        if only:
            argv += ["--only", ",".join(only)]
        for name, sequence in cells:
            argv += ["--cell", f"{name}={sequence}"]
        self.process = subprocess.Popen(
            [*argv, *extra],
            stdout=subprocess.PIPE if capture else subprocess.DEVNULL,
            stderr=subprocess.STDOUT,
            text=True,
        )
        self.session = open_session(self.client_config(role), 30.0)

    def client_config(self, role: str | None = "operator") -> zenoh.Config:
        """A client config for this router; in secure mode with ``role``'s certificate
        (``role=None``: none at all)."""
        conf = make_config(mode="client", connect=[self.endpoint])
        if self.secure is not None:
            from common.fabric.certs import CertDir, client_settings

            certs = CertDir(self.secure)
            settings = client_settings(certs, role or "operator")
            if role is None:  # trust the router, but show no certificate of our own
                settings = {k: v for k, v in settings.items() if "connect_" not in k}
            apply_settings(conf, settings)
        return conf

    def wait_info(
        self, predicate: Callable[[Info], bool], timeout_s: float = 60.0, robot: str | None = None
    ) -> Info:
        return wait_info(self.session, predicate, timeout_s, robot or self.robot)

    @property
    def board(self) -> StatusBoard:
        """The services' status keys, the chain and the model, as :attr:`session` sees them."""
        return self.board_of(self.robot)

    def board_of(self, robot: str) -> StatusBoard:
        """:attr:`board` of one robot of a fleet."""
        if robot not in self._boards:
            self._boards[robot] = StatusBoard(self.session, robot)
        return self._boards[robot]

    def wait_ready(
        self,
        timeout_s: float = 120.0,
        model_id: str | None = None,
        services: Iterable[str] | None = None,
        robot: str | None = None,
    ) -> str:
        """Wait until every service (or ``services``) is ready on the chain's model.

        Returns the model id (``model_id``: wait for that one). ``TimeoutError`` names
        each service that is not ready. A service that publishes no status at all is counted
        out after a few seconds, as ``moirs up`` does.
        """
        wanted = self.services if services is None else list(services)
        board = self.board_of(robot or self.robot)
        return board.wait_ready(wanted, timeout_s, model_id, silent_s=SILENT_S)

    def command(self, key: str, message: Message, timeout_s: float = 10.0) -> Ack:
        """Send a command as a query; raise :class:`CommandRefused` if its owner refused it."""
        ack = command(self.session, key, message, timeout_s=timeout_s)
        if not ack.accepted:
            raise CommandRefused(key, ack)
        return ack

    def plug(self, unit: str, timeout_s: float = 10.0, robot: str | None = None) -> Ack:
        """Plug a simulated module; the Ack's details name the new chain and its model id."""
        return self.command(keys.sim_plug(robot or self.robot), Plug(unit), timeout_s)

    def unplug(self, position: int, timeout_s: float = 10.0, robot: str | None = None) -> Ack:
        """Unplug the simulated module at ``position`` and those behind it."""
        return self.command(keys.sim_unplug(robot or self.robot), Unplug(position), timeout_s)

    def stop(self, timeout_s: float = 60.0) -> tuple[int, str]:
        """Ctrl-C, as a user would; returns the exit status (130 for a clean stop after the
        Ctrl-C, as every moirs command) and what it printed."""
        for board in self._boards.values():
            board.close()
        self._boards.clear()
        if not self.session.is_closed():
            self.session.close()
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGINT)
        try:
            output, _ = self.process.communicate(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.process.kill()
            output, _ = self.process.communicate()
        return self.process.returncode, output or ""

    def close(self) -> None:
        self.stop()
