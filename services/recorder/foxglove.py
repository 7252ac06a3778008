"""The recorder's Foxglove option (on in ``moirs record``): the arm in 3-D in the same file.

For every URDF, scene and joint state it records, the recorder also writes the Foxglove
messages of :class:`services.foxglove.messages.FoxgloveTranslator` (``foxglove.FrameTransforms``
for every link, ``foxglove.SceneUpdate`` of the parts and obstacles), JSON with foxglove-sdk's
JSON Schemas, on ``moirs/{robot}/foxglove/...`` channels marked ``zenoh_kind`` = ``derived``:
they were never on the wire, and replay leaves them out. Opening the file in Foxglove (with
``services/foxglove/layouts/moirs.json``) then shows the moving arm with no set-up.

A robot's model and scene put before the recorder started (or before a new file) are asked
for once, when the robot's first sample arrives, so the arm is drawn in every file.

A sample that does not translate (a bad URDF, a joint state that does not cover the model)
is counted in ``errors`` and logged once per key; the recording goes on regardless.
"""

from __future__ import annotations

import logging

from common.fabric import keys
from services.foxglove.messages import FoxgloveMessage, FoxgloveTranslator, schema_bytes
from services.recorder.mcap_log import McapLog

__all__ = ["KIND_DERIVED", "FoxgloveRecording"]

log = logging.getLogger("moirs.recorder.foxglove")

KIND_DERIVED = "derived"


class FoxgloveRecording:
    """Adds Foxglove channels to an :class:`McapLog` as its samples are written."""

    def __init__(self) -> None:
        self._translators: dict[str, FoxgloveTranslator] = {}
        self._log: McapLog | None = None
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._sequence: dict[int, int] = {}
        self._failed: set[str] = set()
        self.errors = 0
        self.written = 0

    def _translator(self, key: str) -> FoxgloveTranslator | None:
        """The robot's translator; None for a key that is not a robot's. (The model and scene
        a robot had before the recording began reach it too: the recorder asks for the
        current state first and writes it through :meth:`on_sample`.)"""
        parts = keys.split(key)
        if parts is None:
            return None
        translator = self._translators.get(parts[0])
        if translator is None:
            translator = self._translators[parts[0]] = FoxgloveTranslator(parts[0])
        return translator

    def _channel(self, mcap: McapLog, message: FoxgloveMessage) -> int:
        if mcap is not self._log:  # a new file (rotation): register everything again
            self._log, self._schemas, self._channels, self._sequence = mcap, {}, {}, {}
        channel_id = self._channels.get(message.topic)
        if channel_id is None:
            # McapLog registers moirs message schemas only; these are foxglove-sdk's.
            writer = mcap._writer
            schema_id = self._schemas.get(message.schema)
            if schema_id is None:
                schema_id = writer.register_schema(
                    name=message.schema, encoding="jsonschema", data=schema_bytes(message.schema)
                )
                self._schemas[message.schema] = schema_id
            channel_id = writer.register_channel(
                topic=message.topic,
                message_encoding="json",
                schema_id=schema_id,
                metadata={
                    "zenoh_kind": KIND_DERIVED,
                    "zenoh_encoding": "application/json",
                    "source": "moirs-foxglove",
                },
            )
            self._channels[message.topic] = channel_id
        return channel_id

    def on_sample(self, mcap: McapLog, key: str, payload: bytes, log_time_ns: int) -> None:
        """Write the Foxglove messages of one recorded sample (a put) on ``key``."""
        translator = self._translator(key)
        if translator is None or not translator.wants(key):
            return
        messages: list[FoxgloveMessage] = []
        try:
            messages = translator.translate(key, payload, log_time_ns)
        except Exception as exc:  # a bad sample must not stop the recording
            self.errors += 1
            if key not in self._failed:
                self._failed.add(key)
                log.warning("no Foxglove messages for %s: %s: %s", key, type(exc).__name__, exc)
        for message in messages:
            channel_id = self._channel(mcap, message)
            # Straight to the writer: McapLog.message_count stays the count of recorded samples.
            sequence = self._sequence.get(channel_id, 0)
            self._sequence[channel_id] = sequence + 1
            mcap._writer.add_message(
                channel_id=channel_id,
                log_time=log_time_ns,
                data=message.to_json(),
                publish_time=log_time_ns,
                sequence=sequence,
            )
            self.written += 1
