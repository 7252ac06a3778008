"""``moirs actuator-bus``: the Zenoh side of the actuator bus (docs/actuator-bus.md).

Listens to ``model/info`` and ``discovery/sequence`` (each new model brings the drives up),
``bus/trajectory`` (execute, or refuse with the reason on ``bus/status``) and ``bus/stop``.
Puts ``bus/joint_states`` every cycle from the TPDOs and ``bus/status`` on change (and answers
queries on it with the latest).
"""

from __future__ import annotations

import argparse
import threading

import can
import zenoh

from common.canbus.args import add_can_arguments, open_can_bus
from common.fabric import keys
from common.fabric.cli_types import number
from common.fabric.exceptions import MessageError, MoirsError
from common.fabric.messages import JSON_ENCODING, ModelInfo, Sequence, Status, Stop, Trajectory
from common.fabric.service import ReplyError, Service, request
from services.actuator_bus.drives import interpolation_period
from services.actuator_bus.executor import ActuatorBus, BusOptions
from services.actuator_bus.motion import DEFAULT_START_TOLERANCE_RAD, TrajectoryRefused, bus_model

__all__ = ["BusService", "add_arguments", "main"]

SERVICE_NAME = "actuator_bus"


class BusService:
    """Wires an :class:`ActuatorBus` to the keys of ``service``'s robot."""

    def __init__(
        self,
        service: Service,
        *,
        can_bus: can.BusABC,
        options: BusOptions | None = None,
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
        )
        self._status_key = keys.bus_status(robot)
        self._info: ModelInfo | None = None
        self._sequences: dict[str, str] = {}  # model id -> sequence, from discovery
        self._lock = threading.Lock()
        self.bus = ActuatorBus(can_bus, self._put_status, self._joint_states.put, options)
        service.subscribe(keys.model_info(robot), self._on_info, ModelInfo)
        service.subscribe(keys.discovery_sequence(robot), self._on_sequence, Sequence)
        service.subscribe(keys.bus_trajectory(robot), self._on_trajectory, Trajectory)
        service.subscribe(keys.bus_stop(robot), self._on_stop, Stop)

    def start(self) -> BusService:
        self.bus.start()
        threading.Thread(target=self._fetch_latest, daemon=True, name="bus-fetch").start()
        return self

    def close(self) -> None:
        self.bus.close()

    def _put_status(self, status: Status) -> None:
        self._status.publish({self._status_key: status})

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
    def _on_sequence(self, message: Sequence, sample: zenoh.Sample | None) -> None:
        with self._lock:
            self._sequences[message.model_id] = message.sequence
            info = self._info if self._info and self._info.model_id == message.model_id else None
        if not message.sequence:
            return  # an empty chain: nothing to drive
        self.bus.on_model(bus_model(message.model_id, message.sequence, info))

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
        self.bus.on_model(bus_model(message.model_id, sequence, message))

    def _on_trajectory(self, message: Trajectory, sample: zenoh.Sample) -> None:
        try:
            self.bus.execute(message)
        except TrajectoryRefused as exc:
            self.service.log.warning("%s", exc)

    def _on_stop(self, message: Stop, sample: zenoh.Sample) -> None:
        self.bus.stop(message.reason or "")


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
        "--following-error-rad",
        type=number("following-error window", "rad", minimum=0, exclusive_minimum=True),
        default=defaults.following_error_rad,
        metavar="RAD",
        help=f"following-error window written to 0x6065 (default: {defaults.following_error_rad})",
    )


def main(conf: zenoh.Config, args: argparse.Namespace) -> int:
    options = BusOptions(
        cycle_hz=args.cycle_hz,
        start_tolerance_rad=args.start_tolerance_rad,
        following_error_rad=args.following_error_rad,
    )
    with zenoh.open(conf) as session, Service(session, args.robot, SERVICE_NAME) as svc:
        can_bus = open_can_bus(args, session)
        bus_service = BusService(svc, can_bus=can_bus, options=options).start()
        try:
            svc.wait()
        finally:
            bus_service.close()
            can_bus.shutdown()
    return 0
