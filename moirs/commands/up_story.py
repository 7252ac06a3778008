"""The console of ``moirs up``: one line per thing that happened, as the services say it.

Nothing here is derived a second time: a chain change is printed as discovery's sequence
words it (its ``changes``: "module 3 L1 plugged", "module 2 lost: no heartbeat for 0.3 s"), a
fault as the faulty service's status says it, and ``model ready`` only once every service
``moirs up`` started is ``ready`` on the chain's model (their status keys, through
:class:`common.fabric.readiness.StatusBoard`), tied to the change that led to it::

    chain: module 4 L1 plugged: H1-L3(pivot=90,port=45)-L1-L1 (4 modules)
    model ready: H1-L3(pivot=90,port=45)-L1-L1  model id mod4-…  (4 DoF),
        1.4 s after "module 4 L1 plugged"

(the ready line is one line; it is folded here)
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterable

from common.fabric.lifecycle import StatusReporter
from common.fabric.messages import ModelInfo, Sequence, ServiceStatus
from common.fabric.readiness import Change, StatusBoard, not_ready

__all__ = ["STATUS_NAME", "UpConsole"]

#: the status (and liveliness) name of a ``moirs up`` child, where it is not the child's name
STATUS_NAME = {"actuator-bus": "actuator_bus", "record": "recorder", "view": "viewer"}
#: a running service that has put no status this long after its token is counted out of
#: readiness (a service that does not report yet), and the ready line says so
SILENT_S = 5.0


class UpConsole:
    """Prints the story of one robot's system; feed it :class:`Change` s and call :meth:`tick`."""

    def __init__(self, children: Iterable[str], emit: Callable[[str], None] | None = None) -> None:
        self.services = [STATUS_NAME.get(c, c) for c in children]
        self._emit = emit or (lambda line: print(line, flush=True))
        self._lock = threading.RLock()
        self.board: StatusBoard | None = None
        self._ready_on: str | None = None
        self._last_change = "start-up"
        self._last_change_s = time.monotonic()
        self._faults: dict[str, str] = {}
        self._empty_since_s: float | None = None
        self._info_wait_s = 0.0
        #: set by ``moirs up`` when it stops the services: their going is no news then
        self.stopping = False
        #: ``moirs up``'s own status (service ``up``): ready only when every child is, so
        #: that a client (``moirs status --wait``) never takes a half-started system as ready
        self.reporter: StatusReporter | None = None

    def attach(self, board: StatusBoard) -> None:
        """Start telling the story of ``board`` (after its initial values)."""
        with self._lock:
            self.board = board
            chain = board.chain
            if chain is not None:
                self._emit(f"chain: {_describe(chain)}")
        self.tick()

    def on_change(self, change: Change) -> None:
        with self._lock:
            if self.board is None:
                return  # initial values: :meth:`attach` tells them
            if change.what == "chain":
                self._on_chain(change.value)  # type: ignore[arg-type]
            elif change.what == "status":
                self._on_status(change.value)  # type: ignore[arg-type]
            elif (
                change.what == "alive"
                and not change.value
                and change.service in self.services
                and not self.stopping
            ):
                self._emit(f"{change.service}: gone (its liveliness token ended)")
            self.tick()

    def _on_chain(self, chain: Sequence | None) -> None:
        self._last_change_s = time.monotonic()
        if chain is None:
            self._last_change = "the chain became empty"
            # Discovery says why on its status key, just after it deletes the sequence: the
            # line waits for those words (a moment at most; see tick).
            self._empty_since_s = time.monotonic()
            discovery = self.board.statuses().get("discovery") if self.board else None
            if discovery is not None and discovery.model_id is None and discovery.reason:
                self._say_empty(discovery.reason.removeprefix("chain empty: "))  # it came first
            return
        said = "; ".join(chain.changes)
        self._last_change = said or f"chain {chain.sequence}"
        self._emit(f"chain: {_describe(chain)}")

    def _say_empty(self, why: str) -> None:
        self._empty_since_s = None
        self._last_change = why or self._last_change
        self._emit(f"chain: empty{': ' + why if why else ''}")

    def _on_status(self, status: ServiceStatus) -> None:
        name = status.service
        if name == "discovery" and self._empty_since_s is not None and status.model_id is None:
            self._say_empty(status.reason.removeprefix("chain empty: "))
        if status.state == "fault":
            if self._faults.get(name) != status.reason:
                self._faults[name] = status.reason
                self._emit(f"{name}: fault on {status.model_id or 'no model'}: {status.reason}")
        elif name in self._faults and status.state == "ready":
            del self._faults[name]
            self._emit(f"{name}: recovered: {status.reason or 'ready'}")

    def recorder_lag(self) -> str:
        """What the recorder's status says of its backlog (its lag), or ""."""
        status = self.board.statuses().get("recorder") if self.board is not None else None
        if status is None:
            return ""
        lag = {k: v for k, v in status.details.items() if "lag" in k or "backlog" in k}
        return ", ".join(f"{k} {v}" for k, v in lag.items())

    def tick(self) -> None:
        """Print ``model ready`` when the whole system has just become ready on a model."""
        with self._lock:
            board = self.board
            if board is None:
                return
            now = time.monotonic()
            if self._empty_since_s is not None and now - self._empty_since_s >= 1.0:
                self._say_empty("")  # discovery said nothing more: the bare fact
            silent = board.silent(self.services, SILENT_S)
            current = board.ready_on(self.services, silent_s=SILENT_S)
            if current is None:
                self._ready_on = None  # not (or no more) ready: the next ready line is news
                self._report_not_ready(board, silent)
                return
            if self._ready_on == current:
                return
            info = board.model
            if info is None or info.model_id != current:
                # model/info may trail the statuses by a moment: wait for it (2 s at most)
                self._info_wait_s = self._info_wait_s or now
                if now - self._info_wait_s < 2.0:
                    return
            self._info_wait_s = 0.0
            self._ready_on = current
            self._emit(self._ready_line(current, info, silent, now))
            if self.reporter is not None:
                self.reporter.report(
                    "ready", current, f"every service ready: {', '.join(self.services)}"
                )

    def _report_not_ready(self, board: StatusBoard, silent: list[str]) -> None:
        """``moirs up``'s own status: not ready, and which of its services hold it back."""
        if self.reporter is None:
            return
        model_id = board.current_model_id()
        if model_id is None:
            self.reporter.report("waiting", None, "no model: the chain is empty or not found yet")
            return
        counted = [s for s in self.services if s not in silent]
        why = not_ready(board.statuses(), board.alive(), counted, model_id)
        self.reporter.report("loading", model_id, "; ".join(why)[:400] or "model/info pending")

    def _ready_line(
        self, model_id: str, info: ModelInfo | None, silent: list[str], now: float
    ) -> str:
        chain = self.board.chain if self.board is not None else None
        sequence = (info.sequence if info is not None and info.model_id == model_id else None) or (
            chain.sequence if chain is not None else "?"
        )
        dof = f"{info.dof} DoF" if info is not None and info.model_id == model_id else "? DoF"
        after = f'{now - self._last_change_s:.1f} s after "{self._last_change}"'
        line = f"model ready: {sequence}  model id {model_id}  ({dof}), {after}"
        if silent:
            line += f" (no status from {', '.join(silent)})"
        return line


def _describe(chain: Sequence) -> str:
    n = len(chain.modules)
    what = f"{chain.sequence} ({n} module{'s' if n != 1 else ''})"
    return f"{'; '.join(chain.changes)}: {what}" if chain.changes else what
