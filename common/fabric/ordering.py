"""Commands handled in the order they arrived, across keys.

zenoh-python runs each subscriber's and each queryable's callback on a Python thread of its
own (``zenoh.handlers.Callback(..., indirect=True)``, the default). Samples of one session
arrive in the order they were sent, but two keys' callbacks then race: a scene put right
before a plan query could miss that plan, and a ``bus/stop`` put right after a
``bus/trajectory`` could reach Python first (seen in CI).

Two remedies, by what the handler does:

- :func:`in_order` runs a callback on Zenoh's receiving thread itself, in arrival order with
  every other such callback of the session (the planner's scene and plan queue). Only for
  handlers that take microseconds to a millisecond and never wait for Zenoh: that thread
  also brings what they would wait for, and while it waits for the GIL nothing else of the
  session is received.
- Where the receiving thread must never wait for Python (the actuator bus, whose CAN
  feedback shares the session; the simulator's commands, issue 14), the order comes from the
  router's timestamp of each sample instead (:func:`order_of`): a Zenoh router stamps every
  sample it routes, in the order it received them (an NTP64 hybrid logical clock, strictly
  increasing), and one client's samples reach it in the order they were sent (one link, one
  priority). A query, or a sample on a peer-to-peer link, has no stamp: it takes the
  receiver's clock on arrival (:func:`ntp64_now`), on the same scale; on one machine both are
  the same clock, across machines they compare to within the clocks' offset.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import zenoh

__all__ = ["in_order", "ntp64_now", "order_of", "wall_s_of"]

_NS_PER_S = 1_000_000_000


def in_order(callback: Callable[[Any], None]) -> zenoh.handlers.Callback[Any]:
    """``callback`` as a Zenoh handler run on the receiving thread, in arrival order."""
    return zenoh.handlers.Callback(callback, indirect=False)


def ntp64_now() -> int:
    """The system clock as a 64-bit NTP time (seconds since the Unix epoch in the high 32
    bits, the fraction in the low 32), as Zenoh's timestamps are."""
    seconds, frac_ns = divmod(time.time_ns(), _NS_PER_S)
    return (seconds << 32) | ((frac_ns << 32) // _NS_PER_S)


def order_of(timestamp: zenoh.Timestamp | None) -> int | None:
    """The NTP64 time of a sample's timestamp as an int (lossless: the clock's logical
    counter lives in the low bits), or None when the sample has none."""
    if timestamp is None:
        return None
    return int(str(timestamp.get_time_as_ntp64()))


def wall_s_of(timestamp: zenoh.Timestamp) -> float:
    """A Zenoh timestamp as UNIX seconds (the NTP64 time; its logical counter is below 1 ns)."""
    ntp = int(str(timestamp.get_time_as_ntp64()))
    return (ntp >> 32) + (ntp & 0xFFFFFFFF) / 2**32
