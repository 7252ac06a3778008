"""The ``zenoh`` python-can interface between buses, as separate processes would use it.

Each bus opens its own Zenoh client session to the test router, so frames really cross it.
"""

from __future__ import annotations

import can
import pytest

from common.canbus.zenoh_bus import ZenohBus


def _bus(router, channel: str, **kwargs) -> can.BusABC:  # type: ignore[no-untyped-def]
    return can.Bus(interface="zenoh", channel=channel, zenoh_connect=router.endpoint, **kwargs)


def _wait_linked(a: can.BusABC, b: can.BusABC) -> None:
    """Until a frame from ``a`` reaches ``b``: subscriptions take a moment to propagate."""
    for _ in range(200):
        a.send(can.Message(arbitration_id=0x7FF, data=b"", is_extended_id=False))
        if b.recv(0.01) is not None:
            while b.recv(0.05) is not None:
                pass
            return
    pytest.fail("the two buses never linked")


def test_entry_point_frames_and_receive_own_messages(zenoh_router) -> None:  # type: ignore[no-untyped-def]
    with (
        _bus(zenoh_router, "moirs/test/can-own") as plain,
        _bus(zenoh_router, "moirs/test/can-own", receive_own_messages=True) as echoing,
    ):
        assert isinstance(plain, ZenohBus)
        _wait_linked(plain, echoing)
        _wait_linked(echoing, plain)
        while plain.recv(0.05) is not None:
            pass
        while echoing.recv(0.05) is not None:
            pass

        frame = can.Message(arbitration_id=0x181, data=bytes(range(8)), is_extended_id=False)
        plain.send(frame)
        got = echoing.recv(2.0)
        assert (
            got is not None and got.arbitration_id == 0x181 and bytes(got.data) == bytes(range(8))
        )
        assert got.is_rx
        assert plain.recv(0.2) is None, "a bus without receive_own_messages got its own frame"

        echoing.send(can.Message(arbitration_id=0x201, data=b"\x01\x02", is_extended_id=False))
        own = echoing.recv(2.0)
        assert own is not None and own.arbitration_id == 0x201 and not own.is_rx
        other = plain.recv(2.0)
        assert other is not None and other.arbitration_id == 0x201 and other.is_rx


def test_extended_ids_and_separate_channels(zenoh_router) -> None:  # type: ignore[no-untyped-def]
    with (
        _bus(zenoh_router, "moirs/test/can-a") as a,
        _bus(zenoh_router, "moirs/test/can-a") as b,
        _bus(zenoh_router, "moirs/test/can-b") as elsewhere,
    ):
        _wait_linked(a, b)
        a.send(can.Message(arbitration_id=0x1ABCDE01, data=b"\xff", is_extended_id=True))
        got = b.recv(2.0)
        assert got is not None and got.is_extended_id and got.arbitration_id == 0x1ABCDE01
        assert elsewhere.recv(0.2) is None


def test_bad_channel_is_named(zenoh_router) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(can.CanInitializationError, match="moirs/test/\\*"):
        _bus(zenoh_router, "moirs/test/*")
