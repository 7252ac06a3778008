"""numba, compiled once per machine: the cache directory and the compile lock of the project.

The compiled loops of moirs (the IK's :mod:`common.model.algorithm.ik_loop`, the planner's
:mod:`services.planner.bounds`) take 20-60 s to compile on a 2-core machine, and 0.3-1.5 s to
load from numba's on-disk cache. numba's default cache lives next to the sources, and a
process that finds no cache compiles for itself: on a fresh clone, every process that starts
before the first one has finished compiles again, each for tens of seconds (issue 23: more
than 30 s for the planner at load 6-8).

So the project decides where the cache is, and compiles under a file lock:

- ``cache_dir()``: ``$MOIRS_NUMBA_CACHE_DIR``, else numba's own ``$NUMBA_CACHE_DIR``, else
  ``$XDG_CACHE_HOME/moirs/numba`` (``~/.cache/moirs/numba``). Importing this module sets
  ``numba.config.CACHE_DIR`` to it; every module with ``@njit(cache=True)`` imports
  :data:`njit` from here, so its dispatchers look there.
- ``compile_once(dispatchers, warm)``: runs ``warm()`` (a call that makes numba compile or
  load ``dispatchers``) at once when all of them have a cache index on disk; otherwise under
  an exclusive ``flock`` on ``<cache>/compile.lock``, so that of several processes starting
  together one compiles and the others, once it is done, load what it wrote.

``python -m services.planner.warm`` runs every warm-up once (at install or first run).
"""

from __future__ import annotations

import fcntl
import os
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import numba
from numba import njit

__all__ = ["cache_dir", "compile_once", "is_cached", "njit"]


def cache_dir() -> Path:
    """Where the project keeps numba's compiled code (created on demand)."""
    for name in ("MOIRS_NUMBA_CACHE_DIR", "NUMBA_CACHE_DIR"):
        value = os.environ.get(name)
        if value:
            return Path(value).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "moirs" / "numba"


def _configure() -> None:
    path = cache_dir()
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError:
        return  # unwritable: numba falls back to its own locations
    # numba reads CACHE_DIR when a cached dispatcher is first compiled or loaded, so this
    # works even when numba was imported before us.
    numba.config.CACHE_DIR = str(path)  # type: ignore[attr-defined]


_configure()


def is_cached(dispatcher: Any) -> bool:
    """Whether ``dispatcher`` (an ``@njit(cache=True)`` function) has a cache index on disk."""
    cache = getattr(dispatcher, "_cache", None)
    cache_file = getattr(cache, "_cache_file", None)
    index = getattr(cache_file, "_index_path", None)
    return index is not None and os.path.exists(index)


def compile_once(dispatchers: Iterable[Any], warm: Callable[[], object]) -> float:
    """Run ``warm()``; if any of ``dispatchers`` has no cache yet, under the compile lock.

    Returns the seconds spent waiting for the lock (0 when the cache was there)."""
    if all(is_cached(d) for d in dispatchers):
        warm()
        return 0.0
    path = cache_dir()
    path.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    with open(path / "compile.lock", "a+") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        waited = time.monotonic() - t0
        try:
            warm()  # compiles and writes the cache, or loads what the lock's last holder wrote
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)
    return waited
