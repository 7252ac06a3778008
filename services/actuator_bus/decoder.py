"""Trajectory payloads decoded in a process of their own, off the bus process's GIL.

``json.loads`` is one C call that holds the GIL for the whole payload: 10 MB took 2 s on the
loaded 2-core box, and a thread of the bus doing it froze the timing loop and the stop for as
long. So the bus hands the raw bytes of ``bus/trajectory`` to a child process
(``python -m services.actuator_bus.decoder``, started once, at niceness 5), which validates them
(:meth:`Trajectory.from_json`: the schema and the message's own checks) and sends back only
arrays (:class:`~.check.TrajectoryArrays`) over its stdout. Reading and writing a pipe
releases the GIL, and the arrays cost the bus a ``memcpy``.

Framing, both ways: an 8-byte little-endian length, then that many bytes. A reply is a 4-byte
header length, a JSON header (``{"error": ...}`` or ``{"model_id", "joint_names", "points"}``)
and, after a good header, ``t``, ``q``, ``v``, ``a`` as float64.

A payload under :data:`INLINE_BYTES` (a planner's few seconds of 10 ms points) is decoded in
the calling thread: that holds the GIL for a few milliseconds at most, less than the trip
through the pipe. If the child dies (killed, out of memory) the payload is refused with the
reason and a new child is started for the next one.
"""

from __future__ import annotations

import json
import logging
import os
import struct
import subprocess
import sys
import threading
from pathlib import Path
from typing import IO, Any

import numpy as np

from common.fabric.exceptions import MessageError, MoirsError
from services.actuator_bus.check import TrajectoryArrays, trajectory_arrays

__all__ = ["INLINE_BYTES", "DecoderProcess", "decode_arrays"]

log = logging.getLogger("moirs.actuator_bus")

_LEN = struct.Struct("<Q")
_HEADER = struct.Struct("<I")
_REPO = Path(__file__).resolve().parents[2]
#: payloads under this many bytes are decoded in the caller's thread (json.loads of 64 KiB
#: takes about 1 ms on an idle core)
INLINE_BYTES = 64 * 1024


def decode_arrays(payload: bytes) -> TrajectoryArrays:
    """The arrays of a ``bus/trajectory`` payload, or raise :class:`MessageError` (the same
    validation as every subscriber's)."""
    from common.fabric.messages import Trajectory

    return trajectory_arrays(Trajectory.from_json(payload))


def _read_exactly(stream: IO[bytes], n: int) -> bytes:
    data = stream.read(n)
    if data is None or len(data) != n:
        raise EOFError(f"pipe closed after {0 if data is None else len(data)} of {n} bytes")
    return data


def _encode_reply(payload: bytes) -> bytes:
    header: dict[str, Any]
    try:
        arrays = decode_arrays(payload)
    except MessageError as exc:
        header, body = {"error": str(exc)}, b""
    except Exception as exc:  # a bug: an answer all the same
        header, body = {"error": f"{type(exc).__name__}: {exc}"}, b""
    else:
        header = {
            "model_id": arrays.model_id,
            "joint_names": list(arrays.joint_names),
            "points": len(arrays.t),
        }
        body = b"".join(
            np.ascontiguousarray(x).tobytes() for x in (arrays.t, arrays.q, arrays.v, arrays.a)
        )
    head = json.dumps(header).encode()
    return _HEADER.pack(len(head)) + head + body


def _serve(stdin: IO[bytes], stdout: IO[bytes]) -> None:  # pragma: no cover (the child)
    while True:
        try:
            (size,) = _LEN.unpack(_read_exactly(stdin, _LEN.size))
            reply = _encode_reply(_read_exactly(stdin, size))
        except EOFError:
            return
        stdout.write(_LEN.pack(len(reply)) + reply)
        stdout.flush()


def _decode_reply(reply: bytes) -> TrajectoryArrays:
    (head_len,) = _HEADER.unpack_from(reply)
    header = json.loads(reply[_HEADER.size : _HEADER.size + head_len])
    if "error" in header:
        raise MessageError(header["error"])
    m, names = int(header["points"]), tuple(header["joint_names"])
    n = len(names)
    flat = np.frombuffer(reply, dtype=np.float64, offset=_HEADER.size + head_len)
    t = flat[:m].copy()
    q, v, a = (flat[m + i * m * n : m + (i + 1) * m * n].reshape(m, n).copy() for i in range(3))
    return TrajectoryArrays(header["model_id"], names, t, q, v, a)


class DecoderProcess:
    """One child process that decodes trajectory payloads, one at a time (thread-safe)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._process: subprocess.Popen[bytes] | None = None

    def start(self) -> DecoderProcess:
        with self._lock:
            self._ensure()
        return self

    def _ensure(self) -> subprocess.Popen[bytes]:
        if self._process is None or self._process.poll() is not None:
            self._discard()
            env = dict(os.environ)
            env["PYTHONPATH"] = os.pathsep.join(
                p for p in (str(_REPO), env.get("PYTHONPATH", "")) if p
            )
            self._process = subprocess.Popen(
                [sys.executable, "-m", "services.actuator_bus.decoder"],
                stdin=subprocess.PIPE,
                stdout=subprocess.PIPE,
                env=env,
                cwd=_REPO,
            )
        return self._process

    def _discard(self) -> None:
        process, self._process = self._process, None
        if process is not None:
            if process.poll() is None:
                process.kill()
            process.wait(timeout=5.0)
            for stream in (process.stdin, process.stdout):
                if stream is not None:
                    stream.close()

    def decode(self, payload: bytes) -> TrajectoryArrays:
        """The arrays of ``payload``; raises :class:`MessageError` for a bad one and
        :class:`MoirsError` if the child died on it."""
        if len(payload) < INLINE_BYTES:
            return decode_arrays(payload)
        with self._lock:
            process = self._ensure()
            assert process.stdin is not None and process.stdout is not None
            try:
                process.stdin.write(_LEN.pack(len(payload)))
                process.stdin.write(payload)
                process.stdin.flush()
                (size,) = _LEN.unpack(_read_exactly(process.stdout, _LEN.size))
                reply = _read_exactly(process.stdout, size)
            except (EOFError, OSError) as exc:
                self._discard()
                raise MoirsError(f"the trajectory decoder died on this payload ({exc})") from None
        return _decode_reply(reply)

    def close(self) -> None:
        with self._lock:
            self._discard()


#: the child's niceness: decoding is background work, and must not take the CPU from the bus,
#: its drives' simulator or anything else that keeps time on a busy box
CHILD_NICE = 5

if __name__ == "__main__":  # the child
    os.nice(CHILD_NICE)
    _serve(sys.stdin.buffer, sys.stdout.buffer)
