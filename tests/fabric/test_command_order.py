"""Commands of one client on two keys are applied in the order it sent them.

zenoh-python runs each key's callback on a thread of its own, so two commands put back to back
on two keys can reach Python in either order. The router's timestamps keep the order
(common/fabric/ordering.py). Here: the simulator's plug and unplug, put back to back, many
times; real Zenoh sessions on the test router, a real simulated chain on a virtual CAN bus.
The bus's stop and trajectory are tested in tests/bus/test_bus_issue20.py.
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any

import can
import zenoh

from common.fabric import keys
from common.fabric.messages import Plug, Unplug
from common.fabric.ordering import ntp64_now, order_of
from common.fabric.service import Service, put, wait_subscribed
from simulator.chain import SimChain
from simulator.control import SimControl
from tests.conftest import wait_for

ROBOT = "order1"
SEQUENCE = "H1-L3(pivot=90)-L3"
ROUNDS = 25


@contextlib.contextmanager
def _simulator(
    server: zenoh.Session, client: zenoh.Session
) -> Iterator[tuple[SimChain, Service, SimControl]]:
    """A simulated chain served on ``server``, its command keys matched for ``client``."""
    channel = f"order-{time.monotonic_ns()}"
    with (
        SimChain(can.Bus(interface="virtual", channel=channel), SEQUENCE) as chain,
        Service(server, ROBOT, "sim", handle_signals=False) as svc,
        SimControl(svc, chain) as control,
    ):
        assert wait_subscribed(client, keys.sim_plug(ROBOT))
        assert wait_subscribed(client, keys.sim_unplug(ROBOT))
        yield chain, svc, control


def test_a_router_stamp_is_on_the_scale_of_the_local_clock(
    zenoh_session: Callable[[], zenoh.Session],
) -> None:
    sender, receiver = zenoh_session(), zenoh_session()
    stamps: list[int | None] = []
    receiver.declare_subscriber("order1/stamp", lambda s: stamps.append(order_of(s.timestamp)))
    assert wait_subscribed(sender, "order1/stamp")
    before = ntp64_now()
    for _ in range(20):
        sender.put("order1/stamp", b"x")
    wait_for(lambda: len(stamps) == 20, 5.0, "20 samples")
    after = ntp64_now()
    assert all(s is not None for s in stamps), "the router stamps what it routes"
    got = [s for s in stamps if s is not None]
    assert sorted(got) == got and len(set(got)) == 20  # strictly increasing, in sending order
    # within the local clock's window, give or take a millisecond of rounding (2**32 per s)
    assert before - 2**22 <= got[0] and got[-1] <= after + 2**22


def test_a_plug_put_right_before_an_unplug_is_applied_first(
    zenoh_session: Callable[[], zenoh.Session],
) -> None:
    server, client = zenoh_session(), zenoh_session()
    with _simulator(server, client) as (chain, svc, control):
        for k in range(ROUNDS):
            handled = control.handled
            put(client, keys.sim_plug(ROBOT), Plug("L1"))
            put(client, keys.sim_unplug(ROBOT), Unplug(4))
            # the simulator's count of commands taken is the acknowledgement here
            wait_for(lambda h=handled: control.handled >= h + 2, 10.0, f"round {k}")
            assert str(chain.sequence) == SEQUENCE, f"round {k}: {chain.sequence}"
        assert svc.rejected == 0  # no unplug came first and was refused as off the chain


class _LookedAtTooEarly:
    """The plug ring, looked at once just before the plug and the unplug arrive.

    Its ``try_recv`` finds the ring empty, then has the client put a plug and an unplug and
    returns once the server's session has taken the unplug in (``heard``): by then the plug
    is in its ring too, and the unplug in its own, which the worker looks at next. That is
    the rare interleaving that failed in CI (round 13 of 25), made certain.
    """

    def __init__(self, ring: Any, arm: Callable[[], None]) -> None:
        self.ring, self.arm = ring, arm
        self.armed = threading.Event()

    def try_recv(self) -> Any:
        item = self.ring.try_recv()
        if item is None and self.armed.is_set():
            self.armed.clear()
            self.arm()
        return item


def test_an_unplug_found_first_still_waits_for_the_plug_before_it(
    zenoh_session: Callable[[], zenoh.Session],
) -> None:
    server, client = zenoh_session(), zenoh_session()
    heard = threading.Event()
    with _simulator(server, client) as (chain, svc, control):
        # the same session as the rings: its receiving thread fills them, then calls this
        server.declare_subscriber(keys.sim_unplug(ROBOT), lambda _s: heard.set())

        def arm() -> None:
            put(client, keys.sim_plug(ROBOT), Plug("L1"))
            put(client, keys.sim_unplug(ROBOT), Unplug(4))
            assert heard.wait(5.0), "the unplug reached the server"

        ring, handler = control._inputs[0]  # the plug key's subscriber comes first
        early = _LookedAtTooEarly(ring, arm)
        control._inputs[0] = (early, handler)
        for k in range(5):
            heard.clear()
            handled = control.handled
            early.armed.set()
            wait_for(lambda h=handled: control.handled >= h + 2, 10.0, f"round {k}")
            assert not early.armed.is_set(), "the plug ring was looked at while armed"
            assert str(chain.sequence) == SEQUENCE, f"round {k}: {chain.sequence}"
        assert svc.rejected == 0
