"""JSON Schema validation of message payloads, with validators compiled once.

The schemas live in ``common/fabric/schemas/{name}.json`` (draft 2020-12, each with ``$id``,
``title``
and ``version``). Joint states arrive at up to 500 Hz, so a validator is built once per schema
and the error path (``best_match``) is walked only when a payload is bad.
"""

from __future__ import annotations

import json
from functools import cache
from importlib import resources
from typing import Any

import jsonschema
from jsonschema.exceptions import best_match

from common.fabric.exceptions import MessageError

__all__ = ["decode_json", "encode_json", "schema_bytes", "schema_names", "schema_of", "validate"]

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


def _path(parts: Any) -> str:
    return "/" + "/".join(str(p) for p in parts) if parts else "(top level)"


def validate(name: str, obj: Any) -> None:
    """Raise :class:`MessageError` naming the bad value, its path and what was expected."""
    validator = _validator(name)
    if validator.is_valid(obj):
        return
    error = best_match(validator.iter_errors(obj))
    title = schema_of(name).get("title", name)
    expected = f"{error.validator} {error.validator_value!r}"
    raise MessageError(
        f"{title}: at {_path(error.absolute_path)}: {error.message} (expected {expected})"
    )


def _reject_constant(token: str) -> None:
    raise ValueError(f"{token} is not a JSON number")


def decode_json(payload: bytes | bytearray | memoryview | str, title: str) -> Any:
    """Parse UTF-8 JSON strictly (no NaN or Infinity), or raise :class:`MessageError`."""
    try:
        text = payload if isinstance(payload, str) else bytes(payload).decode("utf-8")
        return json.loads(text, parse_constant=_reject_constant)
    except (UnicodeDecodeError, ValueError) as exc:
        shown = bytes(payload[:60]) if not isinstance(payload, str) else payload[:60]
        raise MessageError(f"{title}: payload {shown!r} is not UTF-8 JSON: {exc}") from None


def encode_json(obj: Any, title: str) -> bytes:
    try:
        return json.dumps(obj, separators=(",", ":"), allow_nan=False).encode()
    except (TypeError, ValueError) as exc:
        raise MessageError(f"{title}: cannot encode as JSON: {exc}") from None
