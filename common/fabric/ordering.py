"""Commands handled in the order they arrived, across keys.

zenoh-python runs each subscriber's and each queryable's callback on a Python thread of its
own (``zenoh.handlers.Callback(..., indirect=True)``, the default). Samples of one session
arrive in the order they were sent, but two keys' callbacks then race: a ``bus/stop`` put
right after a ``bus/trajectory`` could be handled first (seen in CI: the trajectory started
8 ms after the stop), and a scene put right before a plan query could miss that plan.

:func:`in_order` runs a callback on Zenoh's receiving thread itself, in arrival order with
every other such callback of the session. Only for handlers that take microseconds to a
millisecond and never wait for Zenoh (that thread also brings what they would wait for):
taking a number, queueing an item for a worker, setting a latch. A handler that may take
longer queues its item from such a callback and does the work on its own thread. Where no
Python may run on the receiving path at all (the simulator's commands, issue 14), one
subscriber on a key expression that covers every command key keeps the order in one ring.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import zenoh

__all__ = ["in_order"]


def in_order(callback: Callable[[Any], None]) -> zenoh.handlers.Callback[Any]:
    """``callback`` as a Zenoh handler run on the receiving thread, in arrival order."""
    return zenoh.handlers.Callback(callback, indirect=False)
