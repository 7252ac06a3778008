"""The JSON messages of design.md §3, one frozen dataclass per message.

Each message class names its schema (``common/fabric/schemas/{SCHEMA}.json``);
:meth:`Message.from_json`
validates a received payload against it and raises :class:`~common.fabric.exceptions.MessageError`
naming the bad value. Field names are a public contract: fields may be added, never renamed.
Fields a receiver does not know are kept in ``extra`` and sent on unchanged, so an older
service passes newer fields through.

Lists arrive as tuples, so that a message stays immutable.

Each message type has a size limit, ``MAX_BYTES``: a larger payload is refused before it is
decoded (:meth:`Message.check_size`), so that a flood of huge payloads costs a length test
each. The limits are documented in docs/keys-and-messages.md.
"""

from __future__ import annotations

import contextlib
import dataclasses
import gc
import operator
from collections import Counter
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any, ClassVar, Self

from common.fabric import keys
from common.fabric.exceptions import MessageError
from common.fabric.validation import decode_json, encode_json, schema_of, validate

__all__ = [
    "ERROR_KINDS",
    "JSON_ENCODING",
    "MESSAGE_TYPES",
    "SERVICE_STATES",
    "STATES",
    "Ack",
    "ErrorReply",
    "Goal",
    "JointState",
    "LivelinessChange",
    "Message",
    "ModelInfo",
    "Module",
    "Obstacle",
    "PlanRequest",
    "Plug",
    "Pose",
    "Record",
    "Scene",
    "Sequence",
    "ServiceStatus",
    "Status",
    "Stop",
    "Trajectory",
    "TrajectoryPoint",
    "Unplug",
    "message_type_for_key",
]

JSON_ENCODING = "application/json"
ERROR_KINDS = (
    "bad_request",
    "unreachable",
    "start_in_collision",
    "goal_in_collision",
    "timeout",
    "no_model",
    "stale_model",
    "internal",
)
STATES = ("idle", "executing", "stopping", "fault")
#: a service's state on the current model (``moirs/{robot}/status/{service}``)
SERVICE_STATES = ("waiting", "loading", "ready", "fault")


def _plain(value: Any) -> Any:
    if isinstance(value, Record):
        return value.to_dict()
    if isinstance(value, tuple | list):
        return [_plain(v) for v in value]
    if isinstance(value, Mapping):
        return {k: _plain(v) for k, v in value.items()}
    return value


_FIELDS: dict[type, tuple[str, ...]] = {}


def _field_names(cls: type) -> tuple[str, ...]:
    """A record class's own fields, in order, without ``extra``: looked up once per class
    (``dataclasses.fields`` on each of 10,000 obstacles took most of a scene's decoding)."""
    names = _FIELDS.get(cls)
    if names is None:
        names = _FIELDS[cls] = tuple(f.name for f in dataclasses.fields(cls) if f.name != "extra")
    return names


def _frozen(value: Any) -> Any:
    if not isinstance(value, list):
        return value
    if list in map(type, value):  # C-level scan: most arrays are flat lists of numbers
        return tuple(_frozen(v) for v in value)
    return tuple(value)


#: a payload this large is decoded with the garbage collector paused (:func:`_gc_paused`)
_GC_PAUSE_BYTES = 16 * 1024


@contextlib.contextmanager
def _gc_paused() -> Iterator[None]:
    """No garbage collection while a large message is decoded.

    A plan reply of 500 points makes some 2,500 containers (tuples, dicts), none of them in
    a cycle, and so triggers several collections of the young generations, whose cost grows
    with the client's own heap: in a client holding 190,000 objects, decoding a farm-cell
    reply took 3.2 ms median with the collector on, 2.5 ms with it paused. A collector that
    was off stays off."""
    enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if enabled:
            gc.enable()


@dataclass(frozen=True)
class Record:
    """A JSON object with known fields; unknown ones are kept in ``extra``.

    ``NESTED`` maps a field to the record type of its value (or of its list's items).
    A field whose value is None is left out of the JSON.
    """

    NESTED: ClassVar[Mapping[str, type[Record]]] = {}
    extra: Mapping[str, Any] = field(default_factory=dict, kw_only=True)

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = dict(self.extra)
        for name in _field_names(type(self)):
            value = getattr(self, name)
            if value is not None:
                out[name] = _plain(value)
        return out

    @classmethod
    def _from_valid(cls, obj: Mapping[str, Any]) -> Self:
        """Build from an already validated object."""
        names = _field_names(cls)
        kwargs: dict[str, Any] = {}
        for name in (n for n in names if n in obj):
            value = obj[name]
            nested = cls.NESTED.get(name)
            if nested is not None:
                if isinstance(value, list):
                    value = nested._many_from_valid(value)
                else:
                    value = nested._from_valid(value)
            else:
                value = _frozen(value)
            kwargs[name] = value
        extra = {k: v for k, v in obj.items() if k not in kwargs}
        return cls(**kwargs, extra=extra)

    @classmethod
    def _many_from_valid(cls, objs: list[Mapping[str, Any]]) -> tuple[Self, ...]:
        """Records from a validated list of objects (a record with many per message, such
        as a trajectory's points, makes them faster)."""
        return tuple(cls._from_valid(obj) for obj in objs)


@dataclass(frozen=True)
class Message(Record):
    """A top-level message with a JSON Schema (``SCHEMA`` names the file)."""

    SCHEMA: ClassVar[str] = ""
    #: payloads larger than this many bytes are refused before decoding
    MAX_BYTES: ClassVar[int] = 64 * 1024

    @classmethod
    def check_size(cls, size: int) -> None:
        """Raise :class:`MessageError` if a payload of ``size`` bytes is over ``MAX_BYTES``."""
        if size > cls.MAX_BYTES:
            raise MessageError(
                f"{cls.title()}: payload of {size} bytes is over the limit of "
                f"{cls.MAX_BYTES} bytes; dropped undecoded"
            )

    @classmethod
    def title(cls) -> str:
        return str(schema_of(cls.SCHEMA)["title"])

    @classmethod
    def version(cls) -> int:
        return int(schema_of(cls.SCHEMA)["version"])

    def check(self) -> None:
        """Cross-field checks JSON Schema cannot express; raise :class:`MessageError`."""

    def to_json(self) -> bytes:
        """UTF-8 JSON; validated, so that a service never sends what it would reject."""
        obj = self.to_dict()
        data = encode_json(obj, self.title())  # first: NaN and inf are "not JSON", said so
        validate(self.SCHEMA, obj)
        self.check()
        return data

    @classmethod
    def from_dict(cls, obj: Any) -> Self:
        validate(cls.SCHEMA, obj)
        message = cls._from_valid(obj)
        message.check()
        return message

    @classmethod
    def from_json(cls, payload: bytes | bytearray | memoryview | str) -> Self:
        cls.check_size(len(payload))
        if len(payload) < _GC_PAUSE_BYTES:
            return cls.from_dict(decode_json(payload, cls.title()))
        with _gc_paused():
            return cls.from_dict(decode_json(payload, cls.title()))


def _same_length(title: str, reference: str, n: int, **arrays: tuple[Any, ...]) -> None:
    for name, values in arrays.items():
        if len(values) != n:
            raise MessageError(
                f"{title}: {name} has {len(values)} values, expected {n} (one per {reference})"
            )


@dataclass(frozen=True)
class Module(Record):
    position: int
    node_id: int
    kind: str
    unit: int
    pivot: float
    port: float
    serial: str


@dataclass(frozen=True)
class Sequence(Message):
    SCHEMA: ClassVar[str] = "sequence"
    MAX_BYTES: ClassVar[int] = 256 * 1024
    NESTED: ClassVar[Mapping[str, type[Record]]] = {"modules": Module}
    sequence: str
    model_id: str
    modules: tuple[Module, ...] = ()
    #: why the chain changed since discovery's last sequence, in words, one item per event
    #: ("module 3 L1 plugged", "module 2 lost: no heartbeat for 0.3 s"); ``moirs up`` prints it
    changes: tuple[str, ...] = ()

    def check(self) -> None:
        positions = [m.position for m in self.modules]
        if positions != list(range(1, len(positions) + 1)):
            raise MessageError(
                f"{self.title()}: module positions {positions} must be 1, 2, ... in order"
            )


@dataclass(frozen=True)
class ModelInfo(Message):
    """``limits`` and ``static_torque_margins`` per joint, ``masses`` in kg per body."""

    SCHEMA: ClassVar[str] = "model_info"
    MAX_BYTES: ClassVar[int] = 1024 * 1024
    model_id: str
    dof: int
    joint_names: tuple[str, ...]
    sequence: str | None = None
    limits: tuple[Mapping[str, Any], ...] | None = None
    masses: tuple[float, ...] | None = None
    static_torque_margins: tuple[Any, ...] | None = None

    def check(self) -> None:
        _same_length(self.title(), "degree of freedom", self.dof, joint_names=self.joint_names)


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
class ErrorReply(Message):
    """Sent as ``{"error": {"kind": ..., "message": ...}}``; ``kind`` is one of ``KINDS``."""

    SCHEMA: ClassVar[str] = "error_reply"
    KINDS: ClassVar[tuple[str, ...]] = ERROR_KINDS
    kind: str
    message: str

    def to_dict(self) -> dict[str, Any]:
        return {"error": {**self.extra, "kind": self.kind, "message": self.message}}

    @classmethod
    def _from_valid(cls, obj: Mapping[str, Any]) -> Self:
        error = dict(obj["error"])
        return cls(kind=error.pop("kind"), message=error.pop("message"), extra=error)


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
class Status(Message):
    """``model_id`` is empty while no model is loaded."""

    SCHEMA: ClassVar[str] = "status"
    STATES: ClassVar[tuple[str, ...]] = STATES
    state: str
    reason: str = ""
    model_id: str = ""


@dataclass(frozen=True)
class Plug(Message):
    SCHEMA: ClassVar[str] = "plug"
    MAX_BYTES: ClassVar[int] = 1024
    unit: str


@dataclass(frozen=True)
class Unplug(Message):
    SCHEMA: ClassVar[str] = "unplug"
    MAX_BYTES: ClassVar[int] = 1024
    position: int


@dataclass(frozen=True)
class Stop(Message):
    SCHEMA: ClassVar[str] = "stop"
    MAX_BYTES: ClassVar[int] = 4096
    reason: str | None = None


@dataclass(frozen=True)
class LivelinessChange(Message):
    """What the recorder logs, on the token's own key, when a liveliness token comes or goes."""

    SCHEMA: ClassVar[str] = "liveliness"
    MAX_BYTES: ClassVar[int] = 4096
    key: str
    alive: bool


@dataclass(frozen=True)
class ServiceStatus(Message):
    """One service's state on the current model, put on ``moirs/{robot}/status/{service}``.

    ``since_ns`` is wall-clock time (ns since the Unix epoch) when ``state`` began;
    ``model_id`` is None while ``waiting`` for a model.
    """

    SCHEMA: ClassVar[str] = "service_status"
    STATES: ClassVar[tuple[str, ...]] = SERVICE_STATES
    service: str
    state: str
    model_id: str | None
    since_ns: int
    reason: str = ""
    details: Mapping[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        out = super().to_dict()
        out["model_id"] = self.model_id  # null is meaningful here: no model yet
        return out


@dataclass(frozen=True)
class Ack(Message):
    """The owner's answer to a command sent as a query: ``accepted`` or ``refused``."""

    SCHEMA: ClassVar[str] = "ack"
    RESULTS: ClassVar[tuple[str, ...]] = ("accepted", "refused")
    result: str
    reason: str = ""
    details: Mapping[str, Any] = field(default_factory=dict)

    @property
    def accepted(self) -> bool:
        return self.result == "accepted"


#: key suffix (after ``moirs/{robot}/``) -> the message type put on it
MESSAGE_TYPES: Mapping[str, type[Message]] = {
    "discovery/sequence": Sequence,
    "model/info": ModelInfo,
    "scene": Scene,
    "bus/trajectory": Trajectory,
    "bus/accepted": Trajectory,
    "bus/stop": Stop,
    "bus/joint_states": JointState,
    "bus/status": Status,
    "sim/plug": Plug,
    "sim/unplug": Unplug,
}


def message_type_for_key(key: str) -> type[Message] | None:
    """The message type put on a concrete moirs key, or None (XML, CAN, unknown keys)."""
    parts = keys.split(key)
    if parts is None:
        return None
    suffix = parts[1]
    if suffix.startswith("alive/") or suffix.startswith("modules/"):
        return LivelinessChange
    if suffix.startswith("status/"):
        return ServiceStatus
    return MESSAGE_TYPES.get(suffix)
