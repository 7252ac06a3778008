"""JSON Schema validation of message payloads, with validators compiled once.

The schemas live in ``common/fabric/schemas/{name}.json`` (draft 2020-12, each with ``$id``,
``title``
and ``version``). Validators are built once per schema. A payload is checked by jsonschema-rs
(Rust: a 10,000-obstacle scene in about 10 ms, where the Python ``jsonschema`` took seconds);
only a bad one is walked again by ``jsonschema``'s ``best_match``, whose messages name the path
and the bad value.

:func:`decode_json` is where hostile payloads stop (issues 11 and 14): every number must be a
finite IEEE double (``1e400`` parses as inf in Python, ``10**400`` as an int no float holds), and
arrays and objects nest at most :data:`MAX_DEPTH` deep. Both errors name the JSON path. The
checks cost a C-speed scan of the text unless a payload looks suspicious, so a joint state at
500 Hz pays almost nothing for them. Error messages are cut to :data:`MAX_ERROR_CHARS`, so that
a 5 MB string never becomes a 15 MB log line.
"""

from __future__ import annotations

import json
import math
import re
from functools import cache
from importlib import resources
from typing import Any

import jsonschema
import jsonschema_rs
import orjson
from jsonschema.exceptions import best_match

from common.fabric.exceptions import MessageError

__all__ = [
    "MAX_DEPTH",
    "MAX_ERROR_CHARS",
    "decode_json",
    "encode_json",
    "schema_bytes",
    "schema_names",
    "schema_of",
    "shorten",
    "validate",
]

#: arrays and objects nest at most this deep (a trajectory needs 4, a model info 3)
MAX_DEPTH = 32
# Enough passes of _max_depth to tell a payload over MAX_DEPTH, which needs more than
# 2 * MAX_DEPTH bytes (counting the brackets first was a third of the check's time).
_CAP = MAX_DEPTH + 1
#: an error message (and so a log line) is cut to this many characters
MAX_ERROR_CHARS = 300

_PACKAGE = "common.fabric"
_FOLDER = "schemas"


def schema_names() -> list[str]:
    """Names of every shipped schema (file stems)."""
    root = resources.files(_PACKAGE).joinpath(_FOLDER)
    return sorted(p.name[:-5] for p in root.iterdir() if p.name.endswith(".json"))


@cache
def schema_bytes(name: str) -> bytes:
    """The schema file's bytes, as the recorder stores them in MCAP."""
    try:
        return resources.files(_PACKAGE).joinpath(_FOLDER, f"{name}.json").read_bytes()
    except FileNotFoundError:
        raise MessageError(f"no message schema named {name!r}") from None


@cache
def schema_of(name: str) -> dict[str, Any]:
    schema: dict[str, Any] = json.loads(schema_bytes(name))
    return schema


@cache
def _validator(name: str) -> jsonschema.protocols.Validator:
    schema = schema_of(name)
    cls = jsonschema.validators.validator_for(schema)
    cls.check_schema(schema)
    return cls(schema)


@cache
def _fast_validator(name: str) -> Any:
    return jsonschema_rs.validator_for(schema_of(name))


def _path(parts: Any) -> str:
    return "/" + "/".join(str(p) for p in parts) if parts else "(top level)"


def shorten(text: str, limit: int = MAX_ERROR_CHARS) -> str:
    """``text``, cut to ``limit`` characters with the original length said, if longer."""
    if len(text) <= limit:
        return text
    return f"{text[:limit]}... ({len(text)} characters in all)"


def validate(name: str, obj: Any) -> None:
    """Raise :class:`MessageError` naming the bad value, its path and what was expected."""
    try:
        if _fast_validator(name).is_valid(obj):
            return
    except ValueError:  # a value jsonschema-rs cannot read (say numpy.float64): jsonschema's call
        pass
    title = schema_of(name).get("title", name)
    error = best_match(_validator(name).iter_errors(obj))
    if error is None:
        # jsonschema accepts what jsonschema-rs refused: only a Python subtype (numpy.float64
        # is a float) does that; over JSON input the two agree
        # (tests/security/test_fuzz_validators.py).
        return
    expected = f"{error.validator} {error.validator_value!r}"
    raise MessageError(
        f"{title}: at {_path(error.absolute_path)}: {shorten(error.message)} "
        f"(expected {shorten(expected, 100)})"
    )


def _reject_constant(token: str) -> None:
    raise ValueError(f"{token} is not a JSON number")


# A number literal that may not fit a finite double: an exponent of 3+ digits, or 300+ digits.
# It also matches harmless text (1e-300, "e123" in a string); those take the slow, exact path.
_SUSPECT_NUMBER = re.compile(r"[eE][+-]?\d{3}|\d{300}")
_FLOAT_MAX = 1.7976931348623157e308


class _NonFinite:
    """Stands for a number literal that no finite double holds, while its path is found."""

    def __init__(self, token: str) -> None:
        self.token = token


def _exact_float(token: str) -> float | _NonFinite:
    value = float(token)
    return value if math.isfinite(value) else _NonFinite(token)


def _exact_int(token: str) -> int | _NonFinite:
    value = int(token)
    return value if abs(value) <= _FLOAT_MAX else _NonFinite(token)


def _find(obj: Any, *, depth_limit: int | None) -> tuple[list[Any], str] | None:
    """Path and reason of the first non-finite number, or of nesting beyond ``depth_limit``."""
    stack: list[tuple[Any, list[Any]]] = [(obj, [])]
    while stack:
        value, path = stack.pop()
        if isinstance(value, _NonFinite):
            shown = shorten(value.token, 40)
            return path, f"{shown} is not a finite number (expected |x| <= {_FLOAT_MAX:.4g})"
        if isinstance(value, dict):
            items: Any = value.items()
        elif isinstance(value, list):
            items = enumerate(value)
        else:
            continue
        if depth_limit is not None and len(path) >= depth_limit:
            return path, f"arrays and objects nest deeper than {depth_limit} levels"
        stack.extend((child, [*path, key]) for key, child in items)
    return None


_STRUCTURE = b'[]{}"'
_NOT_STRUCTURE = bytes(c for c in range(256) if c not in _STRUCTURE)
# Objects nest as arrays do: both become square brackets, so one pattern strips a level.
_AS_BRACKETS = bytes.maketrans(b"{}", b"[]")
_ESCAPE = re.compile(rb"\\.")
_STRING = re.compile(rb'"[^"]*"')


def _max_depth(data: bytes, cap: int | None = None) -> int:
    """How deep arrays and objects nest in valid JSON ``data`` (at most ``cap``, if given):
    C-speed passes, no Python walk."""
    if b"\\" in data:
        data = _ESCAPE.sub(b"", data)  # an escaped quote must not end a string
    structure = data.translate(_AS_BRACKETS, _NOT_STRUCTURE)
    # A string without a bracket in it is a pair of adjacent quotes now: dropping those pairs
    # is a C-speed pass (the regex took 0.3 of the 0.4 ms of a plan reply's check). A quote
    # left over means some string holds a bracket (in a left-to-right pass, the first such
    # string's opening quote ends an odd run of quotes): then cut the strings out exactly.
    brackets = structure.replace(b'""', b"")
    if b'"' in brackets:
        brackets = _STRING.sub(b"", structure)
    # The brackets of valid JSON are balanced and nested: each pass of replace (which does
    # not rescan what it produced) removes the innermost level. A plan reply nests 4 deep,
    # so this is 4 short passes; ``cap`` bounds a hostile payload's passes.
    depth = 0
    while brackets and (cap is None or depth < cap):
        brackets = brackets.replace(b"[]", b"")
        depth += 1
    return depth


def decode_json(payload: bytes | bytearray | memoryview | str, title: str) -> Any:
    """Parse UTF-8 JSON strictly, or raise :class:`MessageError`.

    Rejected: NaN and Infinity literals, numbers beyond a finite double, nesting deeper than
    :data:`MAX_DEPTH`; each error names the JSON path.
    """
    data = payload.encode() if isinstance(payload, str) else bytes(payload)
    try:
        # orjson is strict RFC 8259 and refuses every number that no finite double holds,
        # in C: a plan reply of 200 points decodes in a tenth of the time of the exact path
        obj = orjson.loads(data)
    except orjson.JSONDecodeError:
        return _decode_exactly(payload, data, title)  # says what is wrong, and where
    if len(data) > 2 * MAX_DEPTH and _max_depth(data, _CAP) > MAX_DEPTH:
        found = _find(obj, depth_limit=MAX_DEPTH)
        if found is not None:
            path, reason = found
            raise MessageError(f"{title}: at {_path(path)}: {reason}")
    return obj


def _decode_exactly(payload: bytes | bytearray | memoryview | str, data: bytes, title: str) -> Any:
    """The standard library's parser, with hooks that find the first bad value's path."""
    try:
        text = data.decode("utf-8")
        obj = json.loads(text, parse_constant=_reject_constant)
    except (UnicodeDecodeError, ValueError, RecursionError) as exc:
        shown = bytes(payload[:60]) if not isinstance(payload, str) else payload[:60]
        if isinstance(exc, RecursionError):  # Python's own limit is about 1,000 levels
            raise MessageError(
                f"{title}: payload {shown!r}: arrays and objects nest deeper than "
                f"{MAX_DEPTH} levels"
            ) from None
        raise MessageError(
            f"{title}: payload {shown!r} is not UTF-8 JSON: {shorten(str(exc))}"
        ) from None
    # Cheap gates first (C-speed scans); the exact walk runs only when one of them fires.
    suspect = _SUSPECT_NUMBER.search(text) is not None
    deep = len(data) > 2 * MAX_DEPTH and _max_depth(data, _CAP) > MAX_DEPTH
    if suspect or deep:
        if suspect:
            obj = json.loads(
                text,
                parse_constant=_reject_constant,
                parse_float=_exact_float,
                parse_int=_exact_int,
            )
        found = _find(obj, depth_limit=MAX_DEPTH if deep else None)
        if found is not None:
            path, reason = found
            raise MessageError(f"{title}: at {_path(path)}: {reason}")
    return obj


def encode_json(obj: Any, title: str) -> bytes:
    try:
        return json.dumps(obj, separators=(",", ":"), allow_nan=False).encode()
    except (TypeError, ValueError) as exc:
        raise MessageError(f"{title}: cannot encode as JSON: {exc}") from None
