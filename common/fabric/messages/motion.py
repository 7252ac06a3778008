"""Motion: the :class:`Scene` a plan avoids, a :class:`PlanRequest` and the
:class:`Trajectory` it gets, the bus's :class:`JointState` and :class:`Stop`."""

from __future__ import annotations

import operator
from collections import Counter
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any, ClassVar, Self

from common.fabric.exceptions import MessageError
from common.fabric.messages.record import Message, Record, _same_length

__all__ = [
    "Goal",
    "JointState",
    "Obstacle",
    "PlanRequest",
    "Pose",
    "Scene",
    "Stop",
    "Trajectory",
    "TrajectoryPoint",
]


@dataclass(frozen=True)
class Pose(Record):
    """Position in metres; orientation a unit quaternion ``(x, y, z, w)``."""

    position: tuple[float, float, float]
    orientation: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0)


@dataclass(frozen=True)
class Obstacle(Record):
    """A box (``size``), a cylinder (``radius``, ``length`` along z) or a sphere (``radius``)."""

    NESTED: ClassVar[Mapping[str, type[Record]]] = {"pose": Pose}
    name: str
    shape: str
    pose: Pose
    size: tuple[float, float, float] | None = None
    radius: float | None = None
    length: float | None = None


@dataclass(frozen=True)
class Scene(Message):
    SCHEMA: ClassVar[str] = "scene"
    MAX_BYTES: ClassVar[int] = 4 * 1024 * 1024  # 10,000 obstacles take about 1.5 MB
    NESTED: ClassVar[Mapping[str, type[Record]]] = {"obstacles": Obstacle}
    obstacles: tuple[Obstacle, ...] = ()
    frame: str | None = None

    def check(self) -> None:
        # A Counter, not list.count: 10,000 obstacles took 10.8 s with the quadratic test.
        twice = sorted(n for n, k in Counter(o.name for o in self.obstacles).items() if k > 1)
        if twice:
            raise MessageError(f"{self.title()}: obstacle names {twice} are not unique")


@dataclass(frozen=True)
class Goal(Record):
    """Exactly one of ``joints`` (rad) or ``position`` (tool position, metres)."""

    joints: tuple[float, ...] | None = None
    position: tuple[float, float, float] | None = None


@dataclass(frozen=True)
class PlanRequest(Message):
    SCHEMA: ClassVar[str] = "plan_request"
    NESTED: ClassVar[Mapping[str, type[Record]]] = {"goal": Goal}
    goal: Goal
    start: tuple[float, ...] | None = None
    seed: tuple[float, ...] | None = None
    payload: float | None = None
    execute: bool | None = None
    options: Mapping[str, Any] | None = None


@dataclass(frozen=True)
class TrajectoryPoint(Record):
    """``t`` in seconds from the start; ``q`` rad, ``v`` rad/s, ``a`` rad/s²."""

    t: float
    q: tuple[float, ...]
    v: tuple[float, ...]
    a: tuple[float, ...]

    @classmethod
    def _from_valid(cls, obj: Mapping[str, Any]) -> Self:
        if obj.keys() == _POINT_KEYS:
            return cls._many_from_valid([obj])[0]
        return super()._from_valid(obj)

    @classmethod
    def _many_from_valid(cls, objs: list[Mapping[str, Any]]) -> tuple[Self, ...]:
        # A plan reply has hundreds of points and a client decodes every one: the schema has
        # made q, v and a flat arrays of numbers, so the generic walk is not needed for them,
        # nor the frozen __init__ (five object.__setattr__ calls): 0.3 us a point, not 0.7.
        new, empty, keys = object.__new__, _NO_EXTRA, _POINT_KEYS
        points = []
        for obj in objs:
            if obj.keys() != keys:  # extra fields: kept, through the generic walk
                points.append(super()._from_valid(obj))
                continue
            point = new(cls)
            values = point.__dict__
            values["t"] = obj["t"]
            values["q"] = tuple(obj["q"])
            values["v"] = tuple(obj["v"])
            values["a"] = tuple(obj["a"])
            values["extra"] = empty
            points.append(point)
        return tuple(points)

    @classmethod
    def many(
        cls,
        t_s: Iterable[float],
        q: Iterable[Iterable[float]],
        v: Iterable[Iterable[float]],
        a: Iterable[Iterable[float]],
    ) -> tuple[Self, ...]:
        """Points from parallel sequences (times; rows of q, v, a), as a planner makes them.

        The same points as ``TrajectoryPoint(t, tuple(q_i), ...)`` one by one, without the
        dataclass ``__init__`` (a frozen one sets each field through ``object.__setattr__``):
        a plan has hundreds of points, and this halves their cost."""
        new, empty = object.__new__, _NO_EXTRA
        points = []
        for t, q_i, v_i, a_i in zip(t_s, q, v, a, strict=True):
            point = new(cls)
            point.__dict__.update(t=t, q=tuple(q_i), v=tuple(v_i), a=tuple(a_i), extra=empty)
            points.append(point)
        return tuple(points)


_POINT_KEYS = frozenset(("t", "q", "v", "a"))
_POINT_T = operator.attrgetter("t")
_POINT_ROWS = (operator.attrgetter("q"), operator.attrgetter("v"), operator.attrgetter("a"))
_NO_EXTRA: Mapping[str, Any] = MappingProxyType({})


@dataclass(frozen=True)
class Trajectory(Message):
    SCHEMA: ClassVar[str] = "trajectory"
    # 45,000 six-joint points take about 7.6 MB; the bus's own caps on points and duration
    # then refuse or accept it, with a status that says why.
    MAX_BYTES: ClassVar[int] = 16 * 1024 * 1024
    NESTED: ClassVar[Mapping[str, type[Record]]] = {"points": TrajectoryPoint}
    model_id: str
    joint_names: tuple[str, ...]
    points: tuple[TrajectoryPoint, ...]
    stats: Mapping[str, Any] | None = None

    def check(self) -> None:
        n, points = len(self.joint_names), self.points
        # C-level passes first (a client decodes hundreds of points per plan); the loop
        # below finds and names the first bad point only when one of them fails.
        times = list(map(_POINT_T, points))
        if not any(map(operator.gt, times, times[1:])) and all(
            set(map(len, map(get, points))) <= {n} for get in _POINT_ROWS
        ):
            return
        previous_t = -1.0
        for i, p in enumerate(points):
            if not len(p.q) == len(p.v) == len(p.a) == n:  # the message is built only then
                _same_length(f"{self.title()}: point {i}", "joint name", n, q=p.q, v=p.v, a=p.a)
            if p.t < previous_t:
                raise MessageError(
                    f"{self.title()}: point {i} has t={p.t} s, before the previous "
                    f"t={previous_t} s (times must not decrease)"
                )
            previous_t = p.t


@dataclass(frozen=True)
class JointState(Message):
    """``stamp_ns`` since the UNIX epoch; position rad, velocity rad/s, effort N·m."""

    SCHEMA: ClassVar[str] = "joint_state"
    stamp_ns: int
    name: tuple[str, ...]
    position: tuple[float, ...]
    velocity: tuple[float, ...]
    effort: tuple[float, ...]

    def check(self) -> None:
        # velocity and effort may be empty when a bus does not report them, as in ROS.
        n = len(self.name)
        _same_length(self.title(), "name", n, position=self.position)
        for label, values in (("velocity", self.velocity), ("effort", self.effort)):
            if values:
                _same_length(self.title(), "name", n, **{label: values})


@dataclass(frozen=True)
class Stop(Message):
    SCHEMA: ClassVar[str] = "stop"
    MAX_BYTES: ClassVar[int] = 4096
    reason: str | None = None
