"""Put a trajectory on ``bus/trajectory`` and wait for the bus's answer on ``bus/status``.

The bus answers every trajectory with one status: ``executing`` (accepted), or a reason that
starts with ``refused`` (with a ``refusal`` object naming point, joint, value and limit when
one number was at fault). :func:`execute_on_bus` returns that answer as :class:`BusAnswer`.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass
from typing import Any

import zenoh

from common.fabric import keys
from common.fabric.messages import Status, Trajectory
from common.fabric.service import put

__all__ = ["DEFAULT_ANSWER_TIMEOUT_S", "BusAnswer", "execute_on_bus"]

#: a 50,000-point trajectory is parsed and checked well within this on a loaded box
DEFAULT_ANSWER_TIMEOUT_S = 5.0


@dataclass(frozen=True, slots=True)
class BusAnswer:
    """``accepted``; the bus's ``state`` and ``reason``; the refusal's fields, if any."""

    accepted: bool
    state: str
    reason: str
    refusal: dict[str, Any] | None = None

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {"accepted": self.accepted, "state": self.state}
        out["reason"] = self.reason
        if self.refusal:
            out["refusal"] = self.refusal
        return out


def _answer(status: Status) -> BusAnswer | None:
    refusal = status.extra.get("refusal")
    if status.state == "executing":
        return BusAnswer(True, status.state, status.reason)
    if status.reason.startswith("refused"):
        return BusAnswer(False, status.state, status.reason, refusal)
    return None


def execute_on_bus(
    session: zenoh.Session,
    robot: str,
    trajectory: Trajectory,
    timeout_s: float = DEFAULT_ANSWER_TIMEOUT_S,
) -> BusAnswer:
    """Put ``trajectory`` on the bus and return what the bus said (or that it said nothing)."""
    done = threading.Event()
    answers: list[BusAnswer] = []

    def on_status(sample: zenoh.Sample) -> None:
        try:
            answer = _answer(Status.from_json(sample.payload.to_bytes()))
        except Exception:  # not a status we can read: not the answer
            return
        if answer is not None and not done.is_set():
            answers.append(answer)
            done.set()

    subscriber = session.declare_subscriber(keys.bus_status(robot), on_status)
    try:
        put(session, keys.bus_trajectory(robot), trajectory)
        if not done.wait(timeout_s):
            return BusAnswer(
                False, "unknown", f"refused: the actuator bus did not answer within {timeout_s:g} s"
            )
        return answers[0]
    finally:
        subscriber.undeclare()
