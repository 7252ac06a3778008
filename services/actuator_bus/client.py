"""Send a trajectory to the actuator bus, hear its answer, and wait for the motion's end.

The bus answers a trajectory sent as a query on ``bus/trajectory`` with an
:class:`~common.fabric.messages.Ack` (accepted, with the motion's ``duration_s``, or refused
and why). A bus that does not serve the query form yet answers only on ``bus/status``:
``executing`` (accepted), or a reason that starts with ``refused`` (with a ``refusal`` object
naming point, joint, value and limit when one number was at fault). :func:`execute_on_bus`
tries the query and falls back to the put when nobody answers it; either way it returns a
:class:`BusAnswer`.

:class:`MotionWatch` follows ``bus/status`` from before the trajectory is sent until the
motion has ended: ``done`` (``idle``, "trajectory done"), ``stopped`` (a stop, a model
change) or ``fault``, as MoveIt's execute reports its outcome.
"""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import zenoh

from common.fabric import keys
from common.fabric.messages import Status, Trajectory
from common.fabric.service import NoAnswerError, ReplyError, put, request

__all__ = [
    "DEFAULT_ANSWER_TIMEOUT_S",
    "OUTCOMES",
    "BusAnswer",
    "MotionEnd",
    "MotionWatch",
    "execute_on_bus",
    "motion_outcome",
]

#: a 50,000-point trajectory is parsed and checked well within this on a loaded box
DEFAULT_ANSWER_TIMEOUT_S = 5.0
#: how a motion ends
OUTCOMES = ("done", "stopped", "fault")


@dataclass(frozen=True, slots=True)
class BusAnswer:
    """``accepted``; the bus's ``state`` and ``reason``; the refusal's fields, if any;
    ``details`` of the bus's ``Ack`` (e.g. ``duration_s``); ``via``: ``query`` or ``status``."""

    accepted: bool
    state: str
    reason: str
    refusal: dict[str, Any] | None = None
    details: dict[str, Any] = field(default_factory=dict)
    via: str = "status"

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {"accepted": self.accepted, "state": self.state}
        out["reason"] = self.reason
        if self.refusal:
            out["refusal"] = self.refusal
        if self.details:
            out["details"] = self.details
        out["via"] = self.via
        return out


def _answer(status: Status) -> BusAnswer | None:
    # A refusal first: a busy bus refuses in state "executing" (its own motion goes on), and
    # that state is no acceptance of ours.
    if status.reason.startswith("refused"):
        return BusAnswer(False, status.state, status.reason, status.extra.get("refusal"))
    if status.state == "executing":
        return BusAnswer(True, status.state, status.reason)
    return None


def _by_query(
    session: zenoh.Session, robot: str, trajectory: Trajectory, timeout_s: float
) -> BusAnswer | None:
    """The bus's ``Ack`` to the query form, or None when no queryable answered at once."""
    from common.fabric.service import command

    t0 = time.monotonic()
    try:
        ack = command(session, keys.bus_trajectory(robot), trajectory, timeout_s=timeout_s)
    except NoAnswerError:
        if time.monotonic() - t0 < 0.5 * timeout_s:
            return None  # nobody serves the query form: a bus of the put form only
        # Someone took the query and did not answer: sending it again might run it twice.
        return BusAnswer(
            False, "unknown", f"refused: the actuator bus did not answer within {timeout_s:g} s"
        )
    details = dict(ack.details)
    refusal = details.pop("refusal", None)
    state = "executing" if ack.accepted else str(details.get("state", "unknown"))
    reason = (
        ack.reason
        if ack.accepted or ack.reason.startswith("refused")
        else (f"refused: {ack.reason}")
    )
    return BusAnswer(ack.accepted, state, reason, refusal, details, via="query")


def _by_status(
    session: zenoh.Session, robot: str, trajectory: Trajectory, timeout_s: float
) -> BusAnswer:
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


def execute_on_bus(
    session: zenoh.Session,
    robot: str,
    trajectory: Trajectory,
    timeout_s: float = DEFAULT_ANSWER_TIMEOUT_S,
) -> BusAnswer:
    """Send ``trajectory`` to the bus and return what the bus said (or that it said nothing)."""
    answer = _by_query(session, robot, trajectory, timeout_s)
    if answer is None:
        answer = _by_status(session, robot, trajectory, timeout_s)
    return answer


@dataclass(frozen=True, slots=True)
class MotionEnd:
    """How a motion ended: ``outcome`` in :data:`OUTCOMES`, the bus's last state and reason."""

    outcome: str
    state: str
    reason: str
    elapsed_s: float

    def to_dict(self) -> dict[str, Any]:
        return {
            "outcome": self.outcome,
            "state": self.state,
            "reason": self.reason,
            "elapsed_s": round(self.elapsed_s, 3),
        }


def motion_outcome(status: Status) -> str | None:
    """``done``, ``stopped`` or ``fault`` for a status that ends a motion; None while it runs."""
    if status.state == "fault":
        return "fault"
    if status.state == "idle":
        return "done" if status.reason == "trajectory done" else "stopped"
    return None  # executing (or refusing another's trajectory meanwhile), stopping


class MotionWatch:
    """``bus/status`` from now on: declare it before the trajectory is sent, then :meth:`wait`.

    The statuses queue up from the start, so an end that comes before the sender's reply
    (a short motion, a slow planner reply) is not missed.
    """

    def __init__(self, session: zenoh.Session, robot: str) -> None:
        self._session, self._robot = session, robot
        self._statuses: queue.Queue[Status] = queue.Queue()
        self._subscriber = session.declare_subscriber(keys.bus_status(robot), self._on_status)

    def _on_status(self, sample: zenoh.Sample) -> None:
        try:
            self._statuses.put(Status.from_json(sample.payload.to_bytes()))
        except Exception:  # not a status we can read: nothing to follow
            return

    def wait(
        self,
        duration_s: float,
        reply_timeout_s: float,
        on_tick: Callable[[float], None] | None = None,
    ) -> MotionEnd:
        """Block until the accepted motion (of ``duration_s``) ends; ``on_tick(elapsed_s)``
        about ten times a second. Raises :class:`NoAnswerError` if no end is heard by
        ``duration_s + reply_timeout_s`` and the bus does not say it is still moving."""
        t0 = time.monotonic()
        started = False  # our "executing" seen: an end before it is someone else's
        deadline = t0 + duration_s + reply_timeout_s
        while True:
            try:
                status = self._statuses.get(timeout=0.1)
            except queue.Empty:
                now = time.monotonic()
                if on_tick is not None:
                    on_tick(now - t0)
                if now < deadline:
                    continue
                status = self._current(reply_timeout_s)
                if motion_outcome(status) is None:  # still moving (a slow bus): keep waiting
                    deadline = now + reply_timeout_s
                    continue
                started = True
            if status.state == "executing" and not status.reason.startswith("refused"):
                started = True
                continue
            outcome = motion_outcome(status)
            if outcome is not None and started:
                return MotionEnd(outcome, status.state, status.reason, time.monotonic() - t0)

    def _current(self, timeout_s: float) -> Status:
        try:
            return request(self._session, keys.bus_status(self._robot), Status, timeout_s=timeout_s)
        except NoAnswerError:
            raise NoAnswerError(
                f"the actuator bus said nothing of the motion's end within "
                f"{timeout_s:g} s of its expected end, and did not answer on "
                f"{keys.bus_status(self._robot)}: is the actuator bus running?"
            ) from None
        except ReplyError as exc:
            raise NoAnswerError(
                f"the actuator bus cannot say how the motion ended: {exc}"
            ) from None

    @property
    def session(self) -> zenoh.Session:
        return self._session

    def close(self) -> None:
        self._subscriber.undeclare()

    def __enter__(self) -> MotionWatch:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
