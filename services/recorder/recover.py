"""Turn a truncated MCAP recording (say, after a SIGKILL) into a valid, indexed one.

A killed writer leaves no summary, no footer and maybe half a chunk. The streaming reader
needs neither summary nor footer, so every record up to the damage is read in order and
written anew; the partial record at the end is dropped and counted as truncation.

Recovering never destroys (issue 20): the output is written to a temporary file beside it and
appears under its name only once complete. An existing output is refused unless ``force``, and
the input itself (by path, symlink or hard link: the same device and inode) never is replaced.
"""

from __future__ import annotations

import contextlib
import os
import struct
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import IO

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


def _same_file(a: os.stat_result, b: os.stat_result) -> bool:
    return (a.st_dev, a.st_ino) == (b.st_dev, b.st_ino)


def _check_paths(source: Path, target: Path, force: bool) -> None:
    try:
        source_stat = source.stat()
    except OSError:
        raise RecoverError(f"recording {str(source)!r} does not exist") from None
    if not source.is_file():
        raise RecoverError(f"recording {str(source)!r} is not a file")
    try:
        target_stat: os.stat_result | None = target.stat()
    except FileNotFoundError:
        target_stat = None  # absent, or a dangling symlink: replacing it destroys nothing
    except OSError as exc:
        raise RecoverError(f"cannot check the output {str(target)!r}: {exc}") from None
    if target_stat is not None and _same_file(source_stat, target_stat):
        raise RecoverError(
            f"output {str(target)!r} is the input {str(source)!r} itself (the same file, "
            "maybe by a link): recover needs a new output file"
        )
    if target_stat is not None and not target.is_file():
        raise RecoverError(f"output {str(target)!r} exists and is not a file")
    if (target_stat is not None or target.is_symlink()) and not force:
        raise RecoverError(
            f"output {str(target)!r} exists: expected a new file (--force replaces it)"
        )


def recover(source: str | Path, target: str | Path, *, force: bool = False) -> RecoverStats:
    """Copy every readable record of ``source`` into a fresh, indexed MCAP ``target``.

    ``target`` must not exist unless ``force``; it is never ``source`` itself. It appears
    only when the copy succeeded: a failure leaves whatever was there before untouched.
    """
    source, target = Path(source), Path(target)
    _check_paths(source, target, force)
    try:
        fd, temp_name = tempfile.mkstemp(
            prefix=f".{target.name}.", suffix=".part", dir=target.parent
        )
    except OSError as exc:
        raise RecoverError(f"cannot write beside the output {str(target)!r}: {exc}") from None
    temp = Path(temp_name)
    try:
        with source.open("rb") as src, os.fdopen(fd, "wb") as dst:
            stats = _copy(source, src, dst)
            dst.flush()
            os.fsync(dst.fileno())
        _check_paths(source, target, force)  # again: it may have appeared meanwhile
        if force:
            os.replace(temp, target)
        else:
            os.link(temp, target)  # fails if target exists by now: never overwrites
            temp.unlink()
    except FileExistsError:
        raise RecoverError(
            f"output {str(target)!r} exists: expected a new file (--force replaces it)"
        ) from None
    finally:
        with contextlib.suppress(FileNotFoundError):
            temp.unlink()
    return stats


def _copy(source: Path, src: IO[bytes], dst: IO[bytes]) -> RecoverStats:
    """Every readable record of the stream ``src`` into ``dst``, indexed."""
    schemas: dict[int, int] = {0: 0}
    channels: dict[int, int] = {}
    messages = 0
    truncated: str | None = "no footer"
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
