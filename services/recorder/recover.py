"""Turn a truncated MCAP recording (say, after a SIGKILL) into a valid, indexed one.

A killed writer leaves no summary, no footer and maybe half a chunk. The streaming reader
needs neither summary nor footer, so every record up to the damage is read in order and
written anew; the partial record at the end is dropped and counted as truncation.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from pathlib import Path

from mcap.exceptions import McapError
from mcap.records import Attachment, Channel, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from common.fabric.exceptions import MoirsError

__all__ = ["RecoverError", "RecoverStats", "recover"]


class RecoverError(MoirsError):
    """The input is not an MCAP file at all, or cannot be read."""


@dataclass(frozen=True)
class RecoverStats:
    messages: int
    channels: int
    schemas: int
    #: why reading stopped before the end of a complete file, or None for a complete file
    truncated: str | None


def recover(source: str | Path, target: str | Path) -> RecoverStats:
    """Copy every readable record of ``source`` into a fresh, indexed MCAP ``target``."""
    source, target = Path(source), Path(target)
    if source.resolve() == target.resolve():
        raise RecoverError(f"recover needs a new output file, not the input {str(source)!r}")
    if not source.is_file():
        raise RecoverError(f"recording {str(source)!r} does not exist")
    schemas: dict[int, int] = {0: 0}
    channels: dict[int, int] = {}
    messages = 0
    truncated: str | None = "no footer"
    with source.open("rb") as src, target.open("wb") as dst:
        writer = Writer(dst, compression=CompressionType.NONE)
        started = False
        try:
            for record in StreamReader(src).records:
                if isinstance(record, Header) and not started:
                    writer.start(profile=record.profile, library=record.library)
                    started = True
                    continue
                if not started:
                    writer.start()
                    started = True
                if isinstance(record, Schema) and record.id not in schemas:
                    schemas[record.id] = writer.register_schema(
                        record.name, record.encoding, record.data
                    )
                elif isinstance(record, Channel) and record.id not in channels:
                    channels[record.id] = writer.register_channel(
                        record.topic,
                        record.message_encoding,
                        schemas[record.schema_id],
                        dict(record.metadata),
                    )
                elif isinstance(record, Message) and record.channel_id in channels:
                    writer.add_message(
                        channels[record.channel_id],
                        record.log_time,
                        record.data,
                        record.publish_time,
                        record.sequence,
                    )
                    messages += 1
                elif isinstance(record, Metadata):
                    writer.add_metadata(record.name, dict(record.metadata))
                elif isinstance(record, Attachment):
                    writer.add_attachment(
                        record.create_time,
                        record.log_time,
                        record.name,
                        record.media_type,
                        record.data,
                    )
            truncated = None
        except (McapError, struct.error, EOFError, ValueError, KeyError) as exc:
            if not started:
                raise RecoverError(f"{str(source)!r} is not an MCAP recording: {exc}") from None
            truncated = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
        writer.finish()
    return RecoverStats(messages, len(channels), len(schemas) - 1, truncated)
