"""Many CDR messages of one layout at once, for ``moirs export`` (tens of thousands a second).

rosbags serializes one message at a time, at some tens of microseconds each. A joint state
or a ``/tf`` message of a given arm always has the same layout (same names, same array
lengths), only its numbers change. :class:`CdrLayout` asks rosbags once for the CDR of a
message whose numbers are distinct sentinels, finds where each sentinel landed, and then
writes a whole batch of messages as copies of that template with the numbers put in place
by numpy. The bytes are rosbags' own layout; ``tests/ros2/test_ros2_convert.py`` checks them
against rosbags' serializer over seeded random batches.

:func:`moving_quaternions` is the matching batch of ``/tf`` rotations: one Hamilton product
per joint over all states, instead of one pinocchio call per joint and state.
"""

from __future__ import annotations

import struct
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from services.ros2_bridge import interfaces

__all__ = ["CdrLayout", "moving_quaternions"]

# Sentinels: values whose bytes do not turn up by chance in names, lengths or headers.
_FLOAT_BASE = -1.2345678912345e-297
_INT_BASE = 0x5A3C_1E00


class CdrLayout:
    """CDR of a message type with ``n_floats`` float64 and ``n_ints`` 32-bit numbers free.

    ``build(floats, ints)`` makes the typestore message from the numbers; every number it is
    given must land in the CDR bytes exactly once (checked), so the layout is unambiguous.
    """

    def __init__(
        self,
        msgtype: str,
        build: Callable[[Sequence[float], Sequence[int]], Any],
        n_floats: int,
        n_ints: int,
    ) -> None:
        floats = [_FLOAT_BASE * (1.0 + 0.0625 * k) for k in range(n_floats)]
        ints = [_INT_BASE + 0x01010101 * (k % 16) + 0x40 * (k // 16) for k in range(n_ints)]
        template = interfaces.serialize(build(floats, ints), msgtype)
        float_at = [
            _find_once(template, struct.pack("<d", f), f"float {k}") for k, f in enumerate(floats)
        ]
        int_at = [
            _find_once(template, struct.pack("<I", i), f"int {k}") for k, i in enumerate(ints)
        ]
        self.template = np.frombuffer(template, dtype=np.uint8)
        self._float_index = (np.array(float_at, dtype=np.intp)[:, None] + np.arange(8)).ravel()
        self._int_index = (np.array(int_at, dtype=np.intp)[:, None] + np.arange(4)).ravel()

    def render(self, floats: NDArray[np.float64], ints: NDArray[np.int64]) -> list[bytes]:
        """One CDR message per row of ``floats`` (m, n_floats) and ``ints`` (m, n_ints)."""
        m = floats.shape[0]
        out = np.tile(self.template, (m, 1))
        out[:, self._float_index] = (
            np.ascontiguousarray(floats, dtype="<f8").view(np.uint8).reshape(m, -1)
        )
        out[:, self._int_index] = (
            np.ascontiguousarray(ints, dtype="<u4").view(np.uint8).reshape(m, -1)
        )
        return [row.tobytes() for row in out]


def _find_once(data: bytes, needle: bytes, what: str) -> int:
    at = data.find(needle)
    if at < 0 or data.find(needle, at + 1) >= 0:
        raise ValueError(
            f"CDR template: sentinel {what} found {data.count(needle)} times, expected once"
        )
    return at


def moving_quaternions(
    origin_xyzw: NDArray[np.float64], axis: NDArray[np.float64], angle_rad: NDArray[np.float64]
) -> NDArray[np.float64]:
    """Rotations (m, 4) as x, y, z, w of ``origin * rotation(axis, angle)`` for each angle."""
    a = axis / np.linalg.norm(axis)
    half = 0.5 * np.asarray(angle_rad, dtype=float)
    s, w2 = np.sin(half), np.cos(half)
    x2, y2, z2 = a[0] * s, a[1] * s, a[2] * s
    x1, y1, z1, w1 = origin_xyzw
    return np.stack(
        [
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
        ],
        axis=1,
    )
