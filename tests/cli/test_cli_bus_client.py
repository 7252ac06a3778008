"""services/actuator_bus/client.py against a bus of the put form only (before the query form
of ``bus/trajectory``): the answer still comes from ``bus/status``, and a busy bus's refusal,
put in state ``executing``, is a refusal (issue 24 item 2).

The old bus here is a real Zenoh peer on the test router that does what such a bus did: it
takes the trajectory as a put and answers on ``bus/status`` only.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import zenoh

from common.fabric import keys
from common.fabric.messages import Status, Trajectory, TrajectoryPoint
from common.fabric.service import put
from services.actuator_bus.client import execute_on_bus

ROBOT = "clioldbus"
TRAJECTORY = Trajectory(
    "mod1-0",
    ("joint_1",),
    (TrajectoryPoint(0.0, (0.0,), (0.0,), (0.0,)), TrajectoryPoint(0.5, (0.1,), (0.0,), (0.0,))),
)


def _old_bus(session: zenoh.Session, answer: Status) -> zenoh.Subscriber:
    def on_trajectory(_sample: zenoh.Sample) -> None:
        put(session, keys.bus_status(ROBOT), answer)

    return session.declare_subscriber(keys.bus_trajectory(ROBOT), on_trajectory)


def _until(predicate: Callable[[], bool]) -> None:
    deadline = time.monotonic() + 10.0
    while not predicate():
        assert time.monotonic() < deadline
        time.sleep(0.01)


def test_a_put_only_bus_is_heard_on_its_status(zenoh_session) -> None:
    bus, client = zenoh_session(), zenoh_session()
    subscriber = _old_bus(bus, Status("executing", "trajectory of 2 points, 0.50 s", "mod1-0"))
    try:
        answer = execute_on_bus(client, ROBOT, TRAJECTORY, timeout_s=10.0)
    finally:
        subscriber.undeclare()
    assert answer.accepted and answer.via == "status"
    assert answer.reason == "trajectory of 2 points, 0.50 s"


def test_a_busy_refusal_in_state_executing_is_a_refusal(zenoh_session) -> None:
    bus, client = zenoh_session(), zenoh_session()
    busy = Status("executing", "refused: busy (executing); stop first", "mod1-0")
    subscriber = _old_bus(bus, busy)
    try:
        answer = execute_on_bus(client, ROBOT, TRAJECTORY, timeout_s=10.0)
    finally:
        subscriber.undeclare()
    assert not answer.accepted and answer.reason == "refused: busy (executing); stop first"
    assert answer.to_dict()["accepted"] is False
