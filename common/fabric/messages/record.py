"""The base of every message: :class:`Record` (a JSON object with known fields) and
:class:`Message` (a record with a JSON Schema, a size limit and cross-field checks).

A received payload is size-checked, parsed strictly and validated against its schema before a
record is built; a record is validated again before it is sent, so that a service never sends
what it would reject.
"""

from __future__ import annotations

import contextlib
import dataclasses
import gc
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar, Self

from common.fabric.exceptions import MessageError
from common.fabric.validation import decode_json, encode_json, schema_of, validate

__all__ = ["JSON_ENCODING", "Message", "Record"]

JSON_ENCODING = "application/json"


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
