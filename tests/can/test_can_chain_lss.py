"""Discovery never gives a module's id to the module behind it (issue 21 item 3).

The failure seen under load: an id assignment whose confirmation came late was taken for a
failure, the module activated the id anyway, and the retried LSS commands then reached the
module behind it, which got the same id (or the next one, skipping a module). Real parts: the
simulated chain on python-can's ``virtual`` bus, our LSS master and scanner, canopen's SDO.
"""

from __future__ import annotations

import itertools
import time
from collections.abc import Callable, Iterator

import can
import canopen
import pytest

from common.canbus import objects as od
from services.discovery.lss_master import LssMaster
from services.discovery.scanner import ChainScanner
from simulator import Faults, SimChain
from tests.can.test_can_chain import Watch

_channels = itertools.count()


def _until(predicate: Callable[[], bool], timeout_s: float = 2.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.002)
    return True


@pytest.fixture
def chain_and_network() -> Iterator[tuple[SimChain, canopen.Network]]:
    channel = f"test-lss-{next(_channels)}"
    with SimChain.open("virtual", channel, "H1-H4(pivot=90)-L4(port=30)") as chain:
        network = canopen.Network()
        network.NOTIFIER_CYCLE = 0.05
        network.connect(interface="virtual", channel=channel)
        try:
            yield chain, network
        finally:
            network.disconnect()


def test_an_id_nobody_confirmed_is_taken_back(
    chain_and_network: tuple[SimChain, canopen.Network],
) -> None:
    chain, network = chain_and_network
    first, second = chain.modules[0], chain.modules[1]
    replies = first.lss._send
    first.lss._send = lambda data: None  # module 1 hears everything, its replies are lost
    master = LssMaster(network)
    try:
        assert master.assign_node_id(1, tries=2) is False
        time.sleep(0.05)  # the frames have long been handled on the virtual bus
        # It did receive "configure node id 1", but the master took it back before leaving
        # the configuration state: nobody activated an id the master does not know about.
        assert first.node_id is None and first.lss.pending_node_id == od.NODE_ID_UNCONFIGURED
        assert chain._reachable() == [first], "module 2 stays behind the open switch"
        first.lss._send = replies
        assert master.assign_node_id(1) is True
        assert _until(lambda: first.node_id == 1)
        assert second.node_id is None
    finally:
        master.close()


def test_a_slow_module_keeps_its_id_from_the_module_behind_it(
    chain_and_network: tuple[SimChain, canopen.Network],
) -> None:
    """Module 1 took id 1 and booted, but its SDO answers are lost: the scanner waits."""
    chain, network = chain_and_network
    first, second = chain.modules[0], chain.modules[1]
    transmit = first.transmit
    first.transmit = lambda msg: (  # type: ignore[method-assign]
        None if od.COB_SDO_TX < msg.arbitration_id <= od.COB_SDO_TX + 127 else transmit(msg)
    )
    scanner = ChainScanner(network)
    try:
        assert scanner.extend() is None  # id 1 given, its boot-up heard, no SDO answer
        assert _until(lambda: first.node_id == 1)
        # The module behind is reachable now and answers the probe; it must not get id 1.
        for _ in range(5):
            assert scanner.extend() is None
        assert second.node_id is None
        assert scanner.modules == []
        first.transmit = transmit  # type: ignore[method-assign]
        found = [scanner.extend() for _ in range(3)]
        assert [m.node_id for m in found if m is not None] == [1, 2, 3]
        assert [m.node_id for m in chain.modules] == [1, 2, 3]
        assert [m.identity.serial for m in scanner.modules] == [
            m.identity.serial for m in chain.modules
        ]
    finally:
        scanner.close()


def test_replies_slower_than_every_timeout_never_skip_a_module() -> None:
    """30 ms each way: every LSS and SDO try of the first attempt times out."""
    sequence = "H1-H4(pivot=90)-L4(port=30)"
    channel = f"test-lss-{next(_channels)}"
    with SimChain.open("virtual", channel, sequence, faults=Faults(delay_s=0.03)) as chain:
        from services.discovery.service import Discovery

        discovery = Discovery(can.Bus(interface="virtual", channel=channel))
        watch = Watch(discovery)
        discovery.start()
        try:
            watch.wait_for(sequence, timeout=20)
        finally:
            discovery.close()
        units = sequence.split("-")
        for _t, message in watch.events:
            got = message.sequence.split("-") if message else []
            assert got == units[: len(got)], f"published {got}, not a prefix of {units}"
        assert [m.node_id for m in chain.modules] == [1, 2, 3]
