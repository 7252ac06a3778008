"""Drive a whole ``moirs up`` system from a program: for tests, benchmarks and scripts.

::

    with UpProcess(log_dir, only=("sim", "discovery", "modelgen")) as up:
        info = up.wait_info(lambda i: i["dof"] == 3)
        up.session.put(keys.sim_plug(), b'{"unit": "L1"}')

``moirs up`` runs as a real subprocess on a free loopback port, and :attr:`session` is a
plain Zenoh client of its router, as a user's own program would be.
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
from common.fabric.zenoh_conf import apply_settings, free_tcp_port, make_config, open_session

__all__ = ["UpProcess", "get_bytes", "wait_info"]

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
    ) -> None:
        """``secure``: a ``moirs certs`` directory: mTLS and the ACL, and :attr:`session`
        connects with ``role``'s certificate (:meth:`client_config` for other roles)."""
        self.secure = secure
        scheme = "tls" if secure is not None else "tcp"
        self.endpoint = f"{scheme}/127.0.0.1:{free_tcp_port()}"
        argv = [sys.executable, "-m", "moirs", "up", "--listen", self.endpoint]
        if secure is not None:
            argv += ["--secure", str(secure)]
        argv += ["--log-dir", str(log_dir)]
        argv += ["--record", str(record)] if record is not None else ["--no-record"]
        if only:
            argv += ["--only", ",".join(only)]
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

    def wait_info(self, predicate: Callable[[Info], bool], timeout_s: float = 60.0) -> Info:
        return wait_info(self.session, predicate, timeout_s)

    def stop(self, timeout_s: float = 60.0) -> tuple[int, str]:
        """Ctrl-C, as a user would; returns the exit status and what it printed."""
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
