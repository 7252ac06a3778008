"""``moirs actuator-bus``: the Zenoh side of the actuator bus (docs/actuator-bus.md).

Listens to ``model/info`` and ``discovery/sequence`` (each new model brings the drives up),
``bus/trajectory`` (execute, or refuse with the reason on ``bus/status``; as a query, an
``Ack``) and ``bus/stop`` (:mod:`.intake`: the stop first, trajectories decoded off the GIL).
Puts ``bus/joint_states`` every cycle from the TPDOs and ``bus/status`` on change (and answers
queries on it with the latest); reports on ``status/actuator_bus`` (``StatusReporter``), with
the cycle timing in its details; watches for another master on the CAN bus (:mod:`.intruder`).
"""

from __future__ import annotations

import argparse
import collections.abc
import sys
import threading
from pathlib import Path
from typing import Any

import can
import numpy as np
import zenoh

from common.canbus.args import add_can_arguments, open_can_bus
from common.fabric import keys
from common.fabric.cli_types import number
from common.fabric.exceptions import MessageError, MoirsError
from common.fabric.lifecycle import StatusReporter
from common.fabric.messages import JSON_ENCODING, ModelInfo, Sequence, Status
from common.fabric.service import ReplyError, Service, put, request
from common.fabric.zenoh_conf import get_setting, zenoh_config_from_args
from services.actuator_bus.check import DEFAULT_START_TOLERANCE_RAD
from services.actuator_bus.decoder import DecoderProcess
from services.actuator_bus.drives import interpolation_period
from services.actuator_bus.executor import ActuatorBus, BusOptions
from services.actuator_bus.gateway import GatewayProcess
from services.actuator_bus.intake import CommandIntake
from services.actuator_bus.intruder import IntruderWatch
from services.actuator_bus.limits import BusModel, LimitsRefused, bus_model
from services.actuator_bus.restart import default_state_file

__all__ = ["EXIT_UNRECOVERABLE", "BusService", "add_arguments", "main"]

SERVICE_NAME = "actuator_bus"
#: exit status when the bus cannot recover (the supervisor restarts it)
EXIT_UNRECOVERABLE = 70
#: the timing loop ran no cycle for this long (s): the bus is wedged, exit
_STALL_S = 2.0


class BusService:
    """Wires an :class:`ActuatorBus` to the keys of ``service``'s robot."""

    def __init__(
        self,
        service: Service,
        *,
        can_bus: can.BusABC,
        options: BusOptions | None = None,
        decode_in_process: bool = True,
        gateway_args: collections.abc.Sequence[str] | None = None,
    ) -> None:
        self.service = service
        robot = service.robot
        self._joint_states = service.track(
            service.session.declare_publisher(
                keys.bus_joint_states(robot),
                encoding=zenoh.Encoding(JSON_ENCODING),
                express=True,
                congestion_control=zenoh.CongestionControl.DROP,
            )
        )
        self._status = service.latest(
            keys.bus_status(robot),
            empty_kind="no_model",
            empty_message="the actuator bus has not started",
            # above the commands' priority: the stop's word is not queued behind a flood of
            # trajectories on the router (a status is a state: order across keys is moot)
            priority=zenoh.Priority.INTERACTIVE_HIGH,
        )
        self._status_key = keys.bus_status(robot)
        self._info: ModelInfo | None = None
        self._sequences: dict[str, str] = {}  # model id -> sequence, from discovery
        self._lock = threading.Lock()
        #: why the bus asked to exit, once it did
        self.fatal: str | None = None
        self.report = StatusReporter(service)
        self._closed = threading.Event()
        self._report_due = threading.Event()  # a new bus status for the bus-report thread
        self._ready_at = (0, 0)  # cycles, missed when the drives last came up
        self.bus = ActuatorBus(
            can_bus, self._put_status, self._joint_states.put, options, on_fatal=self._on_fatal
        )
        # Neither the Zenoh callbacks (bus/stop must get through) nor the timing loop wait for
        # a trajectory to be decoded or checked (intake.py).
        # With ``gateway_args`` (the Zenoh flags of a client), bus/trajectory is served by a
        # child process on a session of its own (gateway.py): its bytes never come here.
        self.gateway = (
            None
            if gateway_args is None
            else GatewayProcess(robot, gateway_args, on_ready=lambda _: self._report_due.set())
        )
        self.decoder = DecoderProcess() if decode_in_process and self.gateway is None else None
        self.intake = CommandIntake(service, self.bus, self.decoder, gateway=self.gateway)
        self.intruders = IntruderWatch(self.bus)
        service.subscribe(keys.model_info(robot), self._on_info, ModelInfo)
        service.subscribe(keys.discovery_sequence(robot), self._on_sequence, Sequence)

    def start(self) -> BusService:
        if self.decoder is not None:
            threading.Thread(target=self.decoder.start, daemon=True, name="bus-decoder").start()
        self.bus.start()
        self.intake.start()
        threading.Thread(target=self._fetch_latest, daemon=True, name="bus-fetch").start()
        threading.Thread(target=self._refresh_loop, daemon=True, name="bus-report").start()
        return self

    def close(self) -> None:
        self._closed.set()
        self._report_due.set()
        self.intruders.close()
        self.intake.close()
        self.bus.close()
        if self.decoder is not None:
            self.decoder.close()

    def _on_fatal(self, reason: str) -> None:
        if self.fatal is None:
            self.fatal = reason
            self.service.log.critical("the actuator bus cannot recover: %s; exiting", reason)
            self.service.stop()

    def _put_status(self, status: Status) -> None:
        # The bus decides what to put (every refusal is an answer, even one like the last);
        # LatestValues puts only changes, so a repeat goes out directly.
        if not self._status.publish({self._status_key: status}):
            put(self.service.session, self._status_key, status, **self._status.put_options)
        bus = getattr(self, "bus", None)
        if bus is None:  # the bus's first word, from its constructor
            self._report(status)
            return
        if status.reason.startswith("ready"):
            self._ready_at = (bus.loop.stats.cycles, bus.loop.stats.missed)
        # The service's status (with the timing's percentiles) is said by the bus-report
        # thread, not here: this runs in the stop's path, which waits for nothing else.
        self._report_due.set()

    def _report(self, status: Status) -> None:
        """The bus's state as a service: waiting (no model), loading (a model coming up),
        ready (drives enabled on the current model), fault."""
        bus = getattr(self, "bus", None)
        if bus is None:  # the bus's first word, from its constructor
            self.report.report(
                "fault" if status.state == "fault" else "waiting", None, status.reason
            )
            return
        model_id = status.model_id or None
        reason = ""
        if bus.model_change_pending or status.reason.startswith("bringing up the drives"):
            wanted = bus._wanted
            state, model_id = "loading", wanted.model_id if wanted is not None else model_id
        elif status.state == "fault":
            state = "fault"
        elif bus._ready and model_id is not None and not self.intake.accepting:
            state, reason = "loading", "the trajectory gateway is starting"
        elif bus._ready and model_id is not None:
            state = "ready"
        else:
            state = "waiting"
        reason = reason or (status.reason if state != "ready" else f"driving {status.model_id}")
        self.report.report(state, model_id, reason, **self.timing())

    def timing(self) -> dict[str, Any]:
        """Cycle timing since the drives last came up: cycles, missed, lateness p50/p99."""
        if getattr(self, "bus", None) is None:
            return {}
        stats = self.bus.loop.stats
        cycles0, missed0 = self._ready_at
        late = stats.lateness_us()
        since = late[-min(len(late), max(stats.cycles - cycles0, 0)) :] if len(late) else late
        out: dict[str, Any] = {
            "cycle_hz": self.bus.options.cycle_hz,
            "cycles": int(stats.cycles - cycles0),
            "missed_cycles": int(stats.missed - missed0),
        }
        if len(since):
            p50, p99 = np.percentile(since, [50, 99])
            out.update(lateness_p50_us=round(float(p50), 1), lateness_p99_us=round(float(p99), 1))
        return out

    def _refresh_loop(self) -> None:
        while True:
            self._report_due.wait(StatusReporter.REFRESH_PERIOD_S)
            self._report_due.clear()
            if self._closed.is_set():
                return
            # On each new bus status, and also now and then: a pending model change can end
            # with no new bus status (the same model came back after a chain flap).
            published = getattr(self.bus, "_published", None)
            if published is not None:
                self._report(published)
            else:
                self.report.refresh(**self.timing())

    def _fetch_latest(self) -> None:
        """A late start: ask discovery and modelgen for what they already published."""
        session = self.service.session
        for key, handler, kind in (
            (keys.discovery_sequence(self.service.robot), self._on_sequence, Sequence),
            (keys.model_info(self.service.robot), self._on_info, ModelInfo),
        ):
            try:
                handler(request(session, key, kind, timeout_s=2.0), None)  # type: ignore[arg-type]
            except (ReplyError, MessageError) as exc:
                self.service.log.info("no %s yet (%s)", key, exc)
            except MoirsError as exc:
                self.service.log.warning("%s: %s", key, exc)

    # -- callbacks ----------------------------------------------------------------------------
    def _model(self, model_id: str, sequence: str, info: ModelInfo | None) -> BusModel | None:
        """The model a message claims, or None (said on bus/status) if its limits are refused."""
        try:
            return bus_model(model_id, sequence, info)
        except LimitsRefused as exc:
            self.service.log.warning("%s", exc)
            self.bus.note(f"{exc}; the whole message is refused, the limits are unchanged")
            return None

    def _on_sequence(self, message: Sequence, sample: zenoh.Sample | None) -> None:
        with self._lock:
            self._sequences[message.model_id] = message.sequence
            info = self._info if self._info and self._info.model_id == message.model_id else None
        if not message.sequence:
            return  # an empty chain: nothing to drive
        model = self._model(message.model_id, message.sequence, info)
        if model is None and info is not None:  # the chain without modelgen's refused claim
            model = self._model(message.model_id, message.sequence, None)
        if model is not None:
            self.bus.on_model(model)

    def _on_info(self, message: ModelInfo, sample: zenoh.Sample | None) -> None:
        with self._lock:
            self._info = message
            sequence = message.sequence or self._sequences.get(message.model_id)
        if not sequence:
            self.service.log.warning(
                "model/info %s has no sequence and discovery has not named it yet; waiting",
                message.model_id,
            )
            return
        model = self._model(message.model_id, sequence, message)
        if model is None:
            with self._lock:  # a refused claim is no claim: discovery's sequence stands alone
                if self._info is message:
                    self._info = None
            return
        self.bus.on_model(model)


_positive_hz = number("cycle rate", "Hz", minimum=0, exclusive_minimum=True)


def _cycle_hz(text: str) -> float:
    hz = _positive_hz(text)
    try:
        interpolation_period(1.0 / hz)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"cycle rate {text} Hz: {exc}") from None
    return hz


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_can_arguments(parser)
    defaults = BusOptions()
    group = parser.add_argument_group("actuator bus")
    group.add_argument(
        "--cycle-hz",
        type=_cycle_hz,
        default=defaults.cycle_hz,
        metavar="HZ",
        help=f"SYNC and RPDO rate (default: {defaults.cycle_hz:g})",
    )
    group.add_argument(
        "--start-tolerance-rad",
        type=number("start tolerance", "rad", minimum=0, exclusive_minimum=True),
        default=DEFAULT_START_TOLERANCE_RAD,
        metavar="RAD",
        help="refuse a trajectory that starts farther than this from the "
        f"measured position (default: {DEFAULT_START_TOLERANCE_RAD})",
    )
    group.add_argument(
        "--state-file",
        type=Path,
        default=None,
        metavar="PATH",
        help="marker written while executing, so that a restarted bus reports the abort "
        "(default: $XDG_RUNTIME_DIR or the temp dir, moirs-ROBOT-HASH-actuator-bus.executing, "
        "HASH of the Zenoh endpoints)",
    )
    group.add_argument(
        "--following-error-rad",
        type=number("following-error window", "rad", minimum=0, exclusive_minimum=True),
        default=defaults.following_error_rad,
        metavar="RAD",
        help=f"following-error window written to 0x6065 (default: {defaults.following_error_rad})",
    )


#: the GIL switch interval of the bus process, s. Python's 5 ms lets a trajectory check on
#: another thread hold the timing loop past its 10 ms cycle: on an idle core, 20 checks of
#: 45,000 points missed 3-12 of 66-78 cycles at 5 ms and none at 0.5 ms (bench_bus_safety.py)
SWITCH_INTERVAL_S = 0.0005


def gateway_args(args: argparse.Namespace) -> list[str] | None:
    """The Zenoh flags for the trajectory gateway (:mod:`.gateway`), or None to serve
    ``bus/trajectory`` in this process.

    Only a client has one: the child opens a second link to the same router with the same
    flags and config file (so the same certificate and ACL rights). A peer or router that
    listens would listen twice, and a peer reaches its peers through its own links only.
    """
    if get_setting(zenoh_config_from_args(args), "mode") != "client":
        return None
    flags = ["--mode", "client"]
    for endpoint in args.connect or ():
        flags += ["--connect", endpoint]
    if args.config:
        flags += ["--config", str(args.config)]
    return flags


def main(conf: zenoh.Config, args: argparse.Namespace) -> int:
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    options = BusOptions(
        cycle_hz=args.cycle_hz,
        start_tolerance_rad=args.start_tolerance_rad,
        following_error_rad=args.following_error_rad,
        state_file=args.state_file
        or default_state_file(args.robot, repr((args.connect, args.listen, args.config))),
    )
    with zenoh.open(conf) as session, Service(session, args.robot, SERVICE_NAME) as svc:
        can_bus = open_can_bus(args, session, functions=("nmt", "emcy", "pdo", "sdo"))
        bus_service = BusService(
            svc, can_bus=can_bus, options=options, gateway_args=gateway_args(args)
        ).start()
        stats = bus_service.bus.loop.stats
        try:
            cycles = stats.cycles
            while not svc.wait(_STALL_S):
                if stats.cycles == cycles:  # the timing loop is stuck: nothing else can help
                    bus_service._on_fatal(f"no cycle ran for {_STALL_S:g} s")
                    break
                cycles = stats.cycles
        finally:
            bus_service.close()
            can_bus.shutdown()
    return EXIT_UNRECOVERABLE if bus_service.fatal else 0
