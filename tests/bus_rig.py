"""The actuator-bus test rig: router, simulated chain with its dynamics, the real discovery
service, the actuator bus and a client, all in this process (real CAN frames on a python-can
virtual bus, real Zenoh on loopback). Used by tests/bus/test_actuator_bus.py and test_bus_*.py.
"""

from __future__ import annotations

import contextlib
import json
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TypeVar

import can
import numpy as np
import ruckig
import zenoh

from common.canbus.objects import COB_RPDO1, POSITION_UNITS_PER_RAD
from common.fabric import keys
from common.fabric.messages import ServiceStatus, Status, Trajectory, TrajectoryPoint
from common.fabric.service import Service, put, request
from services.actuator_bus.executor import BusOptions
from services.actuator_bus.service import BusService
from services.discovery.service import Discovery
from simulator.chain import SimChain
from simulator.twin import ArmTwin

T = TypeVar("T")
CYCLE_HZ = 100.0
HEARTBEAT_MS = 100


def first_after(
    lock: threading.Lock,
    stamped: list[tuple[float, T]],
    pred: Callable[[T], bool],
    after: float,
    timeout_s: float,
    poll_s: float = 0.005,
) -> tuple[float, T] | None:
    """The first ``(t, item)`` of ``stamped`` (appended under ``lock``) with ``t >= after``
    and ``pred(item)``, waiting up to ``timeout_s``; None if none came."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        with lock:
            for t, item in stamped:
                if t >= after and pred(item):
                    return t, item
        time.sleep(poll_s)
    return None


@dataclass
class Rig:
    robot: str
    chain: SimChain
    client: zenoh.Session
    service: BusService | None = None
    channel: str = ""  #: the python-can virtual channel of the chain
    statuses: list[tuple[float, Status]] = field(default_factory=list)
    states: list[tuple[float, dict]] = field(default_factory=list)
    rpdo: list[tuple[float, int, float]] = field(default_factory=list)  # t, node, target rad
    lock: threading.Lock = field(default_factory=threading.Lock)

    def status(self) -> Status:
        with self.lock:
            return self.statuses[-1][1]

    def wait_status(
        self, pred: Callable[[Status], bool], timeout_s: float = 5.0, after: float = 0.0
    ) -> tuple[float, Status]:
        found = first_after(self.lock, self.statuses, pred, after, timeout_s)
        if found is None:
            raise AssertionError(f"no such status within {timeout_s} s; got {self.statuses[-3:]}")
        return found

    def joint_state(self) -> dict:
        with self.lock:
            return self.states[-1][1]

    def positions_since(self, t0: float) -> np.ndarray:
        """Measured positions (rows) of the joint states received after ``t0`` (monotonic)."""
        with self.lock:
            return np.array([s["position"] for t, s in self.states if t > t0])

    def send(self, trajectory: Trajectory) -> float:
        t = time.monotonic()
        put(self.client, keys.bus_trajectory(self.robot), trajectory)
        return t

    def put(self, key: str, message: object) -> float:
        t = time.monotonic()
        put(self.client, key, message)  # type: ignore[arg-type]
        return t


@contextlib.contextmanager
def make_rig(
    router: object,
    robot: str,
    sequence: str,
    *,
    state_file: Path | None = None,
    cycle_hz: float = CYCLE_HZ,
) -> Iterator[Rig]:
    channel = f"{robot}-{time.monotonic_ns()}"
    twin = ArmTwin()
    chain = SimChain(
        can.Bus(interface="virtual", channel=channel),
        sequence,
        heartbeat_ms=HEARTBEAT_MS,
        drive_factory=twin.drive_factory,
    )
    twin.bind(chain)
    sessions = [zenoh.open(router.client_config()) for _ in range(3)]  # type: ignore[attr-defined]
    disc_session, bus_session, client = sessions
    rig = Rig(robot, chain, client, channel=channel)

    def on_status(sample: zenoh.Sample) -> None:
        with rig.lock:
            rig.statuses.append((time.monotonic(), Status.from_json(sample.payload.to_bytes())))

    def on_state(sample: zenoh.Sample) -> None:
        with rig.lock:
            rig.states.append((time.monotonic(), json.loads(sample.payload.to_bytes())))

    def on_frame(msg: can.Message) -> None:
        node = msg.arbitration_id - COB_RPDO1
        if 1 <= node <= 127 and len(msg.data) == 4:
            target = int.from_bytes(msg.data, "little", signed=True) / POSITION_UNITS_PER_RAD
            rig.rpdo.append((msg.timestamp, node, target))

    subs = [
        client.declare_subscriber(keys.bus_status(robot), on_status),
        client.declare_subscriber(keys.bus_joint_states(robot), on_state),
    ]
    sniffer = can.Bus(interface="virtual", channel=channel)
    notifier = can.Notifier(sniffer, [on_frame])
    try:
        with (
            chain,
            twin,
            Service(disc_session, robot, "discovery", handle_signals=False) as disc_svc,
            Service(bus_session, robot, "actuator_bus", handle_signals=False) as bus_svc,
        ):
            discovery = Discovery(can.Bus(interface="virtual", channel=channel), disc_svc).start()
            bus_can = can.Bus(interface="virtual", channel=channel)
            options = BusOptions(cycle_hz=cycle_hz, state_file=state_file)
            # with its trajectory gateway, a child process, as `moirs actuator-bus` runs it
            gateway = ["--connect", router.endpoint]  # type: ignore[attr-defined]
            rig.service = BusService(
                bus_svc, can_bus=bus_can, options=options, gateway_args=gateway
            ).start()
            gateway_up = rig.service.gateway.ready.wait(30.0)  # type: ignore[union-attr]
            assert gateway_up, "the bus's trajectory gateway did not come up in 30 s"
            try:
                yield rig
            finally:
                rig.service.close()
                discovery.close()
                bus_can.shutdown()
    finally:  # a failed test too: a session left open keeps pytest from exiting
        notifier.stop()
        sniffer.shutdown()
        for sub in subs:
            sub.undeclare()
        for session in sessions:
            session.close()


def ruckig_trajectory(
    model_id: str, q0, q1, *, v_max=1.0, a_max=2.0, j_max=40.0, dt=0.05
) -> tuple[Trajectory, ruckig.Trajectory]:
    """A rest-to-rest ruckig motion sampled every ``dt`` (and at its end) as a Trajectory."""
    n = len(q0)
    inp = ruckig.InputParameter(n)
    inp.current_position, inp.target_position = list(q0), list(q1)
    inp.max_velocity, inp.max_acceleration, inp.max_jerk = [v_max] * n, [a_max] * n, [j_max] * n
    path = ruckig.Trajectory(n)
    ruckig.Ruckig(n).calculate(inp, path)
    times = [*np.arange(0.0, path.duration, dt).tolist(), path.duration]
    points = []
    for t in times:
        q, v, a = path.at_time(t)
        points.append(TrajectoryPoint(t, tuple(q), tuple(v), tuple(a)))
    names = tuple(f"joint_{i + 1}" for i in range(n))
    return Trajectory(model_id, names, tuple(points)), path


def wait_ready(rig: Rig, timeout_s: float = 5.0, after: float = 0.0) -> Status:
    """The bus's status once it says ``ready``, and its service ready on that model too.

    The two are not the same moment: ``bus/status`` says the drives are up, while the
    service (``status/actuator_bus``, what a client's readiness means) says ``loading``
    until its trajectory gateway, a child process, is up as well.
    """
    deadline = time.monotonic() + timeout_s
    status = rig.wait_status(
        lambda s: s.state == "idle" and s.reason.startswith("ready"), timeout_s, after
    )[1]
    key = keys.service_status(rig.robot, "actuator_bus")
    while True:
        service = request(
            rig.client, key, ServiceStatus, timeout_s=max(deadline - time.monotonic(), 0.5)
        )
        if service.state == "ready" and service.model_id == status.model_id:
            return status
        if time.monotonic() >= deadline:
            raise AssertionError(
                f"the bus said {status.reason!r}, but its service is still {service.state}: "
                f"{service.reason} after {timeout_s:g} s"
            )
        time.sleep(0.02)
