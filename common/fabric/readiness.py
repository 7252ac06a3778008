"""A client's view of the whole system: every service's status, the chain and the model.

The services say where they stand on ``moirs/{robot}/status/{service}``
(:class:`~common.fabric.lifecycle.StatusReporter`); a :class:`StatusBoard` follows those keys,
the services' liveliness tokens, discovery's sequence and modelgen's ``model/info``, and
answers the one question a client has: is the system ready on the current model? ::

    with StatusBoard(session, "arm") as board:
        model_id = board.wait_ready(["modelgen", "planner", "actuator_bus"], timeout_s=60)

The system is *ready on model M* when M is the model id of discovery's latest sequence (or,
with no discovery running, of modelgen's ``model/info``) and every service asked for is alive
(its liveliness token is up) and ``ready`` on M. A service whose work does not depend on the
arm may be ready with no model id (``model_id`` null); it counts as ready on any model.
``moirs status``, ``moirs up`` and :mod:`moirs.harness` use it.
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass

import zenoh

from common.fabric import keys
from common.fabric.closing import Closing
from common.fabric.exceptions import MessageError
from common.fabric.messages import ModelInfo, Sequence, ServiceStatus

__all__ = ["Change", "StatusBoard", "not_ready"]


@dataclass(frozen=True)
class Change:
    """What a :class:`StatusBoard` callback is told: ``what`` changed, and its new value.

    ``what`` is ``status`` (``value`` a :class:`ServiceStatus`), ``alive`` (``service`` came
    or went: ``value`` True/False), ``chain`` (a :class:`Sequence`, None: empty) or ``model``
    (a :class:`ModelInfo`, None: withdrawn).
    """

    what: str
    service: str = ""
    value: object = None


def not_ready(
    statuses: dict[str, ServiceStatus], alive: set[str], services: Iterable[str], model_id: str
) -> list[str]:
    """One line for each of ``services`` that is not ready on ``model_id``; [] when all are."""
    lines = []
    for name in services:
        status = statuses.get(name)
        if name not in alive:
            lines.append(f"{name}: not running")
        elif status is None:
            lines.append(f"{name}: no status yet")
        elif status.state != "ready":
            lines.append(f"{name}: {status.state} ({status.reason or 'no reason given'})")
        elif status.model_id not in (None, model_id):
            lines.append(f"{name}: ready on {status.model_id}, not on {model_id}")
    return lines


class StatusBoard(Closing):
    """Follows the status keys, liveliness tokens, chain and model of one robot."""

    def __init__(
        self,
        session: zenoh.Session,
        robot: str = keys.DEFAULT_ROBOT,
        *,
        on_change: Callable[[Change], None] | None = None,
        timeout_s: float = 2.0,
    ) -> None:
        self.robot = keys.validate_robot(robot)
        self._session = session
        self._on_change = on_change
        self._cond = threading.Condition()
        self._statuses: dict[str, ServiceStatus] = {}
        self._alive: set[str] = set()
        self._alive_since: dict[str, float] = {}
        self._chain_known = False
        self._chain: Sequence | None = None
        self._model: ModelInfo | None = None
        self._entities = [
            session.declare_subscriber(keys.service_status_all(robot), self._on_status),
            session.declare_subscriber(keys.discovery_sequence(robot), self._on_chain),
            session.declare_subscriber(keys.model_info(robot), self._on_model),
            session.liveliness().declare_subscriber(
                keys.alive_all(robot), self._on_token, history=True
            ),
        ]
        # The latest of each, for a board that starts after they were put.
        for reply in session.liveliness().get(keys.alive_all(robot), timeout=timeout_s):
            if reply.ok is not None:
                name = str(reply.ok.key_expr).rsplit("/", 1)[-1]
                with self._cond:
                    self._alive.add(name)
                    self._alive_since.setdefault(name, time.monotonic())
        for key, handle in (
            (keys.service_status_all(robot), self._on_status),
            (keys.discovery_sequence(robot), self._on_chain),
            (keys.model_info(robot), self._on_model),
        ):
            for reply in session.get(key, timeout=timeout_s):
                if reply.ok is not None:
                    handle(reply.ok, initial=True)

    def close(self) -> None:
        for entity in self._entities:
            with contextlib.suppress(zenoh.ZError):  # the session closed first
                entity.undeclare()
        self._entities.clear()

    # -- samples -----------------------------------------------------------------------------
    def _notify(self, change: Change) -> None:
        with self._cond:
            self._cond.notify_all()
        if self._on_change is not None:
            self._on_change(change)

    def _on_status(self, sample: zenoh.Sample, initial: bool = False) -> None:
        if sample.kind != zenoh.SampleKind.PUT:
            return
        try:
            status = ServiceStatus.from_json(sample.payload.to_bytes())
        except MessageError:
            return  # not ours to judge; the status table shows what parses
        with self._cond:
            old = self._statuses.get(status.service)
            if initial and old is not None:
                return  # a sample overtook the query's reply: it is newer
            self._statuses[status.service] = status
        if old is None or (old.state, old.model_id, old.reason) != (
            status.state,
            status.model_id,
            status.reason,
        ):
            self._notify(Change("status", status.service, status))

    def _on_token(self, sample: zenoh.Sample) -> None:
        name = str(sample.key_expr).rsplit("/", 1)[-1]
        alive = sample.kind == zenoh.SampleKind.PUT
        with self._cond:
            if alive:
                self._alive.add(name)
                self._alive_since.setdefault(name, time.monotonic())
            else:
                self._alive.discard(name)
                self._alive_since.pop(name, None)
                # its status was said by the session that just ended: a restarted service
                # is ready when it says so again, not because its predecessor was
                self._statuses.pop(name, None)
        self._notify(Change("alive", name, alive))

    def _on_chain(self, sample: zenoh.Sample, initial: bool = False) -> None:
        chain = None
        if sample.kind == zenoh.SampleKind.PUT:
            try:
                chain = Sequence.from_json(sample.payload.to_bytes())
            except MessageError:
                return
        with self._cond:
            if initial and self._chain_known:
                return
            self._chain, self._chain_known = chain, True
        self._notify(Change("chain", value=chain))

    def _on_model(self, sample: zenoh.Sample, initial: bool = False) -> None:
        info = None
        if sample.kind == zenoh.SampleKind.PUT:
            try:
                info = ModelInfo.from_json(sample.payload.to_bytes())
            except MessageError:
                return
        with self._cond:
            if initial and self._model is not None:
                return
            self._model = info
        self._notify(Change("model", value=info))

    # -- what a client asks ------------------------------------------------------------------
    def statuses(self) -> dict[str, ServiceStatus]:
        with self._cond:
            return dict(self._statuses)

    def alive(self) -> set[str]:
        with self._cond:
            return set(self._alive)

    @property
    def chain(self) -> Sequence | None:
        with self._cond:
            return self._chain

    @property
    def model(self) -> ModelInfo | None:
        with self._cond:
            return self._model

    def current_model_id(self) -> str | None:
        """The model id of discovery's latest sequence, else of modelgen's ``model/info``."""
        with self._cond:
            return self._current()

    def _current(self) -> str | None:
        if self._chain_known:
            return self._chain.model_id if self._chain is not None else None
        return self._model.model_id if self._model is not None else None

    def silent(self, services: Iterable[str], silent_s: float | None) -> list[str]:
        """Those of ``services`` alive for ``silent_s`` or more that have put no status.

        A service that reports no status (yet) cannot say it is ready; callers that must
        not wait for it forever count it out, and say so.
        """
        if silent_s is None:
            return []
        now = time.monotonic()
        with self._cond:
            return [
                n
                for n in services
                if n in self._alive
                and n not in self._statuses
                and now - self._alive_since.get(n, now) >= silent_s
            ]

    def _missing(self, names: list[str], current: str, silent_s: float | None) -> list[str]:
        counted = [n for n in names if n not in self.silent(names, silent_s)]
        return not_ready(self._statuses, self._alive, counted, current)

    def ready_on(self, services: Iterable[str], *, silent_s: float | None = None) -> str | None:
        """The current model id if every one of ``services`` is ready on it, else None.

        With ``silent_s``, a service alive that long without any status is counted out.
        """
        names = list(services)
        with self._cond:
            current = self._current()
            if current is None:
                return None
            return None if self._missing(names, current, silent_s) else current

    def wait_ready(
        self,
        services: Iterable[str],
        timeout_s: float,
        model_id: str | None = None,
        *,
        silent_s: float | None = None,
    ) -> str:
        """Wait until ``services`` are ready on the current model (or on ``model_id``).

        Returns the model id; raises ``TimeoutError`` naming each service that is not ready.
        """
        names = list(services)
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                current = self._current()
                if (
                    current is not None
                    and current == (model_id or current)
                    and not self._missing(names, current, silent_s)
                ):
                    return current
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                self._cond.wait(min(left, 0.2))  # silent services count out with time too
            current = self._current()
            if current is None:
                why = ["there is no model: the chain is empty or not discovered yet"]
            elif model_id is not None and current != model_id:
                why = [f"the current model is {current}, not {model_id}"]
            else:
                why = self._missing(names, current, silent_s)
        raise TimeoutError(f"not ready within {timeout_s:g} s: " + "; ".join(why))
