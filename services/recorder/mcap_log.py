"""How Zenoh samples map onto MCAP channels, schemas and messages.

One MCAP channel per (key, Zenoh encoding, sample kind); the channel metadata keeps what a
replay needs to put the sample back exactly:

- ``zenoh_encoding``: the sample's full Zenoh encoding string (with any ``;schema`` suffix);
- ``zenoh_kind``: ``put``, ``delete`` or ``liveliness``.

Message encodings: JSON payloads (Zenoh ``application/json``, or any payload on a key whose
message type design.md §3 defines) are ``json``, with the key's JSON Schema as a
``jsonschema`` schema when there is one. Everything else (URDF/SRDF as ``application/xml``,
raw CAN frames, unknown bytes) keeps its Zenoh encoding's MIME type as the message encoding,
with no schema (id 0), since MCAP has no well-known encoding for them. A liveliness change is
a ``moirs.LivelinessChange`` JSON message on the token's own key. Times are integer
nanoseconds since the UNIX epoch.

A delete (say, ``discovery/sequence`` when the chain becomes empty) is a ``moirs.Delete``
JSON message ``{"key": KEY}`` on a channel of its own (``zenoh_kind`` = ``delete``), never a
0-byte message on the key's JSON channel, which every JSON reader rejects (issue 25).
Recordings from before this wrote the 0-byte form; replay reads both, by ``zenoh_kind``.
"""

from __future__ import annotations

import json
from typing import IO

from mcap.writer import CompressionType, Writer

from common.fabric.closing import Closing
from common.fabric.messages import JSON_ENCODING, LivelinessChange, Message, message_type_for_key
from common.fabric.validation import schema_bytes

__all__ = [
    "DELETE_SCHEMA",
    "KIND_DELETE",
    "KIND_LIVELINESS",
    "KIND_PUT",
    "McapLog",
    "delete_body",
    "message_encoding_for",
]

KIND_PUT = "put"
KIND_DELETE = "delete"
KIND_LIVELINESS = "liveliness"
PROFILE = "moirs"
LIBRARY = "moirs-recorder"
_JSON_MIMES = frozenset({JSON_ENCODING, "text/json", "application/json5"})
DELETE_SCHEMA_NAME = "moirs.Delete"
#: the JSON Schema of a delete record's body
DELETE_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": DELETE_SCHEMA_NAME,
    "description": "A Zenoh delete of KEY, as the recorder logs it (replayed as a delete).",
    "type": "object",
    "required": ["key"],
    "properties": {"key": {"type": "string", "minLength": 1}},
    "additionalProperties": False,
}


def delete_body(key: str) -> bytes:
    """The body of a delete record of ``key``."""
    return json.dumps({"key": key}, separators=(",", ":")).encode()


def _mime(zenoh_encoding: str) -> str:
    return zenoh_encoding.split(";", 1)[0]


def message_encoding_for(key: str, zenoh_encoding: str) -> tuple[str, type[Message] | None]:
    """``(MCAP message encoding, message type or None)`` of samples on ``key``."""
    message_type = message_type_for_key(key)
    if _mime(zenoh_encoding) in _JSON_MIMES or message_type is not None:
        return "json", message_type
    return _mime(zenoh_encoding) or "application/octet-stream", None


class McapLog(Closing):
    """An MCAP file being written; ``channel(...)`` returns a channel id, registering once.

    ``chunk_size`` bounds a chunk in bytes; :meth:`flush` ends the current chunk early, which
    the recorder does on a timer so that a killed process loses at most that interval.
    A file named by path is created, never overwritten: an existing one raises
    ``FileExistsError`` (issue 14: a restarted recorder once truncated a 53-minute recording).
    """

    def __init__(
        self,
        output: str | IO[bytes],
        *,
        chunk_size: int = 1024 * 1024,
        compression: CompressionType = CompressionType.NONE,
    ) -> None:
        self._stream: IO[bytes] | None = open(output, "xb") if isinstance(output, str) else None  # noqa: SIM115
        self._writer = Writer(
            self._stream or output, chunk_size=chunk_size, compression=compression
        )
        self._writer.start(profile=PROFILE, library=LIBRARY)
        self._schemas: dict[str, int] = {}
        self._channels: dict[tuple[str, str, str], int] = {}
        self._sequence: dict[int, int] = {}
        self.message_count = 0
        self._closed = False

    def register_schema(self, message_type: type[Message]) -> int:
        """Schema id of a message type's JSON Schema (registered on first use)."""
        name = message_type.SCHEMA
        schema_id = self._schemas.get(name)
        if schema_id is None:
            schema_id = self._writer.register_schema(
                name=message_type.title(), encoding="jsonschema", data=schema_bytes(name)
            )
            self._schemas[name] = schema_id
        return schema_id

    def register_channel(
        self, key: str, zenoh_encoding: str = "zenoh/bytes", kind: str = KIND_PUT
    ) -> int:
        """The channel id for samples of ``kind`` with ``zenoh_encoding`` on ``key``."""
        ident = (key, zenoh_encoding, kind)
        channel_id = self._channels.get(ident)
        if channel_id is not None:
            return channel_id
        message_type: type[Message] | None
        if kind == KIND_DELETE:
            encoding, schema_id = "json", self._delete_schema()
        else:
            if kind == KIND_LIVELINESS:
                encoding, message_type = "json", LivelinessChange
            else:
                encoding, message_type = message_encoding_for(key, zenoh_encoding)
            schema_id = self.register_schema(message_type) if message_type is not None else 0
        channel_id = self._writer.register_channel(
            topic=key,
            message_encoding=encoding,
            schema_id=schema_id,
            metadata={"zenoh_encoding": zenoh_encoding, "zenoh_kind": kind},
        )
        self._channels[ident] = channel_id
        return channel_id

    def _delete_schema(self) -> int:
        schema_id = self._schemas.get(DELETE_SCHEMA_NAME)
        if schema_id is None:
            schema_id = self._writer.register_schema(
                name=DELETE_SCHEMA_NAME,
                encoding="jsonschema",
                data=json.dumps(DELETE_SCHEMA).encode(),
            )
            self._schemas[DELETE_SCHEMA_NAME] = schema_id
        return schema_id

    def write_delete(
        self, key: str, zenoh_encoding: str, log_time_ns: int, publish_time_ns: int
    ) -> None:
        """Log a delete of ``key`` on its own channel, with a JSON body naming the key."""
        channel_id = self.register_channel(key, zenoh_encoding, KIND_DELETE)
        self.write(channel_id, delete_body(key), log_time_ns, publish_time_ns)

    def write(self, channel_id: int, data: bytes, log_time_ns: int, publish_time_ns: int) -> None:
        sequence = self._sequence.get(channel_id, 0)
        self._sequence[channel_id] = sequence + 1
        self._writer.add_message(
            channel_id=channel_id,
            log_time=log_time_ns,
            data=data,
            publish_time=publish_time_ns,
            sequence=sequence,
        )
        self.message_count += 1

    def write_liveliness(self, key: str, alive: bool, log_time_ns: int) -> None:
        channel_id = self.register_channel(key, JSON_ENCODING, KIND_LIVELINESS)
        self.write(
            channel_id, LivelinessChange(key=key, alive=alive).to_json(), log_time_ns, log_time_ns
        )

    def flush(self) -> None:
        """End the current chunk and hand everything to the OS (survives a SIGKILL)."""
        self._writer.flush()

    def close(self) -> None:
        """Write the summary and indexes; the file is then a valid, indexed MCAP."""
        if self._closed:
            return
        self._closed = True
        self._writer.finish()
        if self._stream is not None:
            self._stream.close()
