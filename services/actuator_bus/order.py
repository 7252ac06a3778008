"""The order of commands: which came first, a trajectory or the stop that cancels it.

zenoh-python runs each key's callback on a thread of its own, so a ``bus/stop`` put right
after a ``bus/trajectory`` can reach Python first (seen in CI: the trajectory then started
8 ms after the stop). The order in which the Python callbacks run is not the order of
arrival. The router's timestamp is: a Zenoh router stamps every sample it routes (an NTP64
hybrid logical clock, strictly increasing), in the order it received them, and one client's
samples reach it in the order they were sent (one link, one priority).

So a command's number is the router's timestamp of its sample when it has one
(:func:`order_of`), else the bus's own clock when the callback runs
(:meth:`~.executor.ActuatorBus.next_seq`: queries carry no timestamp, nor do samples on a
peer-to-peer link). Both are NTP64 times of the same clock on one machine; across machines,
the stamped and unstamped ones compare to within the clocks' offset.
"""

from __future__ import annotations

import time

import zenoh

__all__ = ["ntp64_now", "order_of"]

_NS_PER_S = 1_000_000_000


def ntp64_now() -> int:
    """The system clock as a 64-bit NTP time (seconds since the Unix epoch in the high 32
    bits, the fraction in the low 32), as Zenoh's timestamps are."""
    ns = time.time_ns()
    seconds, frac_ns = divmod(ns, _NS_PER_S)
    return (seconds << 32) | ((frac_ns << 32) // _NS_PER_S)


def order_of(timestamp: zenoh.Timestamp | None) -> int | None:
    """The NTP64 time of a sample's timestamp as an int (lossless: its HLC counter lives in
    the low bits), or None when the sample has none."""
    if timestamp is None:
        return None
    return int(str(timestamp.get_time_as_ntp64()))
