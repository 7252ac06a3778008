"""The files of one recording: a restarted recorder never overwrites, it continues anew.

``moirs record -o NAME.mcap`` writes ``NAME.mcap``; if that exists (the recorder was
restarted after a crash, say by ``moirs up`` or docker-compose), it writes ``NAME.1.mcap``,
then ``NAME.2.mcap`` and so on. Together, in that order, they are the run
(:func:`run_files`); a file cut off by a kill has no summary (:func:`is_complete` is false)
and ``moirs record --recover`` turns it into an indexed one.

This module imports neither Zenoh nor the MCAP writer, so ``moirs up`` may use it cheaply.
"""

from __future__ import annotations

import re
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

__all__ = ["MAX_PARTS", "claim", "is_complete", "part_path", "run_files"]

#: a recorder restarted more often than this gives up rather than fill the disk with parts
MAX_PARTS = 10_000
_MAGIC = b"\x89MCAP0\r\n"
T = TypeVar("T")


def _stem(path: Path) -> tuple[Path, str]:
    suffix = path.suffix or ".mcap"
    return path.with_suffix(""), suffix


def part_path(path: str | Path, index: int) -> Path:
    """``NAME.mcap`` for index 0, ``NAME.{index}.mcap`` after that."""
    path = Path(path)
    if index == 0:
        return path
    stem, suffix = _stem(path)
    return stem.with_name(f"{stem.name}.{index}{suffix}")


def claim(path: str | Path, open_new: Callable[[str], T]) -> tuple[Path, T]:
    """``(name, open_new(name))`` for the first part of ``path`` that does not exist yet.

    ``open_new`` must create its file exclusively (raise ``FileExistsError`` for an
    existing one, as ``open(name, "xb")`` does), so two racing recorders never share a file.
    """
    for index in range(MAX_PARTS):
        candidate = part_path(path, index)
        if candidate.exists():
            continue
        try:
            return candidate, open_new(str(candidate))
        except FileExistsError:
            continue
    raise FileExistsError(f"{str(path)!r} already has {MAX_PARTS} parts; choose a new -o name")


def run_files(path: str | Path) -> list[Path]:
    """Every existing part of the recording ``path``, in the order they were written."""
    path = Path(path)
    stem, suffix = _stem(path)
    pattern = re.compile(rf"^{re.escape(stem.name)}\.(\d+){re.escape(suffix)}$")
    parts = []
    if path.parent.is_dir():
        for candidate in path.parent.iterdir():
            match = pattern.match(candidate.name)
            if match:
                parts.append((int(match.group(1)), candidate))
    ordered = [p for _i, p in sorted(parts)]
    return ([path] if path.exists() else []) + ordered


def is_complete(path: str | Path) -> bool:
    """True for an MCAP file that was closed cleanly: it ends with the footer's magic."""
    path = Path(path)
    try:
        size = path.stat().st_size
        if size < 2 * len(_MAGIC):
            return False
        with path.open("rb") as stream:
            head = stream.read(len(_MAGIC))
            stream.seek(size - len(_MAGIC))
            return head == _MAGIC and stream.read(len(_MAGIC)) == _MAGIC
    except OSError:
        return False
