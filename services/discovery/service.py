"""The discovery service: keep the detected chain current and publish it (design.md §3).

One worker thread owns the bus: it checks heartbeats (an unplug cuts the chain there) from the
first moment one can be late, every ``PROBE_PERIOD`` it probes for a module after the last one
(a plug at the end; ``SETTLED_PROBE_PERIOD`` once the chain has not changed for ``SETTLED_S``),
and on any change it publishes. Publishing: a put of the
:class:`~common.fabric.messages.Sequence` on
``moirs/{robot}/discovery/sequence`` (a delete when the chain becomes empty), a queryable for
the latest, and one liveliness token per module on ``moirs/{robot}/modules/{position}``.

Each sequence says why the chain changed (its ``changes``: "module 4 L1 plugged", "module 2
H2 lost: no heartbeat for 0.31 s, no SDO answer"), and discovery reports on
``moirs/{robot}/status/discovery``: ``ready`` on the chain's model id, ``waiting`` with the
reason while the chain is empty, ``fault`` while the CAN bus is not active.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import threading
import time
from collections.abc import Callable

import can
import canopen
import zenoh

from common.canbus.args import add_can_arguments, open_can_bus
from common.fabric import keys
from common.fabric.closing import Closing
from common.fabric.exceptions import CanProtocolError, ChainEmptyError
from common.fabric.lifecycle import StatusReporter
from common.fabric.messages import JSON_ENCODING, Module
from common.fabric.messages import Sequence as SequenceMessage
from common.fabric.service import Service
from common.model.sequence import Sequence, format_sequence, model_id
from services.discovery.scanner import ChainScanner, DetectedModule

__all__ = ["Discovery", "add_arguments", "main", "sequence_message"]

log = logging.getLogger("moirs.discovery")


def sequence_message(
    modules: list[DetectedModule], changes: tuple[str, ...] = ()
) -> SequenceMessage | None:
    """The published form of a chain; None for an empty chain (the schema needs a sequence)."""
    if not modules:
        return None
    seq = Sequence(tuple(m.unit for m in modules))
    return SequenceMessage(
        sequence=format_sequence(seq),
        model_id=model_id(seq),
        changes=changes,
        modules=tuple(
            Module(
                position=m.position,
                node_id=m.node_id,
                kind=m.descriptor.kind,
                unit=m.descriptor.unit_type,
                pivot=m.descriptor.pivot_deg,
                port=m.descriptor.port_deg,
                serial=m.identity.serial,
                extra={"product_code": m.identity.product_code, "heartbeat_ms": m.heartbeat_ms},
            )
            for m in modules
        ),
    )


class Discovery(Closing):
    """Discovery on ``bus``; publishes through ``service`` when given, and to ``listeners``."""

    #: the loop's shortest sleep; it sleeps until the next probe, bus check or moment a
    #: heartbeat can be late (issue 22: not 100 wake-ups a second on a settled chain)
    TICK = 0.01
    #: ... and its longest
    MAX_SLEEP = 0.1
    #: probe period while the chain is empty or changed within :attr:`SETTLED_S`: a chain
    #: that powers up or takes a burst of plugs is chased at once
    PROBE_PERIOD = 0.02
    #: probe period of a chain settled for :attr:`SETTLED_S`: a plug at its end waits up to
    #: 0.1 s longer to be seen (the model behind it takes a second), and the idle bus carries
    #: a third of the LSS frames (issue 22: 32 a second at 20 ms, each read by every module)
    SETTLED_PROBE_PERIOD = 0.1
    SETTLED_S = 2.0
    BUS_STATE_PERIOD = 1.0
    #: back-off after an unexpected error in the loop, so a broken bus is not hammered
    ERROR_BACKOFF = 0.2

    def __init__(self, bus: can.BusABC, service: Service | None = None) -> None:
        self.bus = bus
        self.service = service
        self.network = canopen.Network(bus)
        # The notifier's receive timeout bounds how long close() takes.
        self.network.NOTIFIER_CYCLE = 0.05
        self.network.connect()
        self.scanner = ChainScanner(self.network)
        self.listeners: list[Callable[[SequenceMessage | None], None]] = []
        self.latest: SequenceMessage | None = None
        self.errors = 0
        self._published_serials: tuple[str, ...] | None = None
        self._tokens: dict[int, tuple[str, zenoh.LivelinessToken]] = {}
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._bus_state = can.BusState.ACTIVE
        self._changes: list[str] = []  # since the last publication, in words
        self._found: list[DetectedModule] = []  # found since the last publication
        self._empty_reason = "no module found yet"
        self.status: StatusReporter | None = None
        if service is not None:
            service.serve(keys.discovery_sequence(service.robot), self._on_query)
            self.status = StatusReporter(service)
            self.status.report("waiting", None, self._empty_reason)

    # -- lifetime ---------------------------------------------------------------------------
    def start(self) -> Discovery:
        self._thread = threading.Thread(target=self._run, daemon=True, name="discovery")
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
        for _, token in self._tokens.values():
            token.undeclare()
        self._tokens.clear()
        self.scanner.close()
        self.network.disconnect()

    def __enter__(self) -> Discovery:
        return self.start()

    # -- the loop ---------------------------------------------------------------------------
    def _run(self) -> None:
        next_probe = next_bus_check = 0.0
        changed_s = time.monotonic()  # the last change of the chain (or the start)
        while not self._stop.is_set():
            try:
                now = time.monotonic()
                if self._check_heartbeats():
                    # A cut is news at once: publish it before chasing the chain's end, which
                    # costs a full probe (3 x 10 ms) and is only needed if a module was added.
                    self._publish()
                    changed_s = now
                changed = False
                if now >= next_probe:
                    # While modules keep turning up, chase the chain's end with full retries.
                    enumerating = self.latest is None or changed
                    while (
                        module := self.scanner.extend(lss_tries=None if enumerating else 1)
                    ) is not None:
                        self._found.append(module)
                        changed = enumerating = True
                    if changed or self.latest is None:
                        changed_s = now
                    settled = now - changed_s >= self.SETTLED_S
                    period = self.SETTLED_PROBE_PERIOD if settled else self.PROBE_PERIOD
                    next_probe = time.monotonic() + period
                if changed:
                    self._publish()
                if now >= next_bus_check:
                    self._check_bus_state()
                    next_bus_check = now + self.BUS_STATE_PERIOD
                self._stop.wait(self._sleep_s(min(next_probe, next_bus_check)))
            except CanProtocolError as exc:
                self.errors += 1
                log.error("chain: %s; retrying", exc)
                self._stop.wait(self.ERROR_BACKOFF)
            except Exception:
                self.errors += 1
                log.exception("discovery loop failed; retrying")
                self._stop.wait(self.ERROR_BACKOFF)

    def _sleep_s(self, due_s: float) -> float:
        """Seconds until ``due_s`` (monotonic) or the first moment a heartbeat can be late,
        whichever is first; within ``TICK`` and ``MAX_SLEEP``. An unplug is seen as soon as
        with a ``TICK`` poll: nothing can be lost before that moment."""
        quiet_ns = self.scanner.quiet_deadline_ns()
        if quiet_ns is not None:
            due_s = min(due_s, quiet_ns / 1e9)
        return min(max(due_s - time.monotonic(), self.TICK), self.MAX_SLEEP)

    def _check_heartbeats(self) -> bool:
        position = self.scanner.lost_position()
        if position is None:
            return False
        removed = self.scanner.cut(position)
        self._note_found()
        first = removed[0] if removed else None
        text = f"module {position} {first.unit if first else ''} lost: {self.scanner.last_loss}"
        if len(removed) == 2:
            text += f" (module {position + 1} went with it)"
        elif len(removed) > 2:
            text += f" (modules {position + 1}-{position + len(removed) - 1} went with it)"
        self._changes.append(text)
        log.info("chain cut: %s", text)
        return True

    def _note_found(self) -> None:
        """Put the modules found since the last publication into words."""
        found, self._found = self._found, []
        found = [m for m in found if m in self.scanner.modules]
        if len(found) == 1:
            self._changes.append(f"module {found[0].position} {found[0].unit} plugged")
        elif found:
            self._changes.append(f"modules {found[0].position}-{found[-1].position} plugged")

    def _check_bus_state(self) -> None:
        try:
            state = self.bus.state
        except Exception as exc:
            log.warning("cannot read the bus state: %s", exc)
            return
        if state != self._bus_state:
            log.warning("CAN bus state %s -> %s", self._bus_state.name, state.name)
            self._bus_state = state
            self._report()

    def _report(self) -> None:
        if self.status is None:
            return
        if self._bus_state != can.BusState.ACTIVE:
            self.status.report("fault", None, f"CAN bus state {self._bus_state.name}")
        elif self.latest is None:
            self.status.report("waiting", None, f"chain empty: {self._empty_reason}")
        else:
            reason = "; ".join(self.latest.changes)
            self.status.report(
                "ready", self.latest.model_id, reason, modules=len(self.latest.modules)
            )

    # -- publishing -------------------------------------------------------------------------
    def _publish(self) -> None:
        self._note_found()
        changes, self._changes = tuple(self._changes), []
        message = sequence_message(self.scanner.modules, changes)
        serials = tuple(m.serial for m in message.modules) if message else ()
        if _same_chain(message, self.latest) and serials == self._published_serials:
            return
        self.latest = message
        self._published_serials = serials
        if message is None:
            self._empty_reason = "; ".join(changes) or "no module"
        log.info(
            "sequence: %s%s",
            message.sequence if message else "(empty)",
            f" ({'; '.join(changes)})" if changes else "",
        )
        self._report()
        if self.service is not None:
            states, key = self.service.states, keys.discovery_sequence(self.service.robot)
            # the modules' tokens first: a client that got the sequence finds them (they
            # reach the router before it, on the same link); the sequence goes through the
            # service's state sender, which no full queue drops it from
            self._update_tokens(serials)
            if message is None:
                states.delete(key)
            else:
                states.put(key, message.to_json(), encoding=zenoh.Encoding(JSON_ENCODING))
        for listener in self.listeners:
            listener(message)

    def _update_tokens(self, serials: tuple[str, ...]) -> None:
        assert self.service is not None
        for position in sorted(self._tokens, reverse=True):
            serial, token = self._tokens[position]
            if position > len(serials) or serials[position - 1] != serial:
                token.undeclare()
                del self._tokens[position]
        liveliness = self.service.session.liveliness()
        for position, serial in enumerate(serials, start=1):
            if position not in self._tokens:
                key = keys.module_token(self.service.robot, position)
                self._tokens[position] = (serial, liveliness.declare_token(key))

    def _on_query(self, query: zenoh.Query) -> SequenceMessage:
        if self.latest is None:
            raise ChainEmptyError("discovery has found no module on the chain")
        return self.latest


def _same_chain(a: SequenceMessage | None, b: SequenceMessage | None) -> bool:
    """The same chain, whatever words came with it."""
    if a is None or b is None:
        return a is b
    return dataclasses.replace(a, changes=()) == dataclasses.replace(b, changes=())


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_can_arguments(parser)


def main(conf: zenoh.Config, args: argparse.Namespace) -> int:
    with zenoh.open(conf) as session, Service(session, args.robot, "discovery") as svc:
        bus = open_can_bus(args, session, functions=("nmt", "emcy", "sdo", "lss"))
        discovery = Discovery(bus, svc).start()
        try:
            svc.wait()
        finally:
            discovery.close()
    return 0
