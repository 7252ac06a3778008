"""The cycle's frames as the drives get them: RPDO1 targets (0x607A, µrad) then the SYNC."""

from __future__ import annotations

import numpy as np
import pytest

from common.canbus.frames import RECORD
from common.canbus.objects import COB_RPDO1, COB_SYNC, POSITION_UNITS_PER_RAD
from services.actuator_bus.drives import DriveBus
from tests.bus_offline import OfflineBus

SEQUENCE = "H1-H4(pivot=90)-H4(port=90)-L1-L4(port=90)-L2"


@pytest.fixture(scope="module")
def drives() -> DriveBus:
    return OfflineBus.make(SEQUENCE).bus.drives


def _packed(drives: DriveBus, q: object, enabled: np.ndarray | None = None) -> np.ndarray:
    DriveBus.send_targets(drives, q, enabled)  # the class's, not the offline bus's recorder
    assert drives._cycle_rows is not None
    rows, count = drives._cycle_rows
    drives._cycle_rows = None
    return np.frombuffer(rows, dtype=RECORD, count=count)


def test_targets_are_rounded_to_microradians_half_to_even_then_the_sync(drives) -> None:  # type: ignore[no-untyped-def]
    q = np.array([0.1, -1.2345675, 2.5e-6, 3.5e-6, -2.5e-6, 2147.483647])
    frames = _packed(drives, q)
    node_ids = [COB_RPDO1 + i for i in range(1, 7)]
    assert frames["id"].tolist() == [*node_ids, COB_SYNC]
    assert frames["dlc"].tolist() == [4] * 6 + [0] and not frames["flags"].any()
    targets = frames["data"][:6, :4].copy().view("<i4")[:, 0].tolist()
    assert targets == np.round(q * POSITION_UNITS_PER_RAD).astype(int).tolist()
    assert targets[2:5] == [2, 4, -2]  # halves to even, as numpy rounds
    assert not frames["data"][6].any() and not frames["data"][:6, 4:].any()


def test_disabled_joints_get_no_target_and_a_list_is_taken_too(drives) -> None:  # type: ignore[no-untyped-def]
    enabled = np.array([True, False, True, True, False, True])
    frames = _packed(drives, [0.5] * 6, enabled)
    assert frames["id"].tolist() == [COB_RPDO1 + i for i in (1, 3, 4, 6)] + [COB_SYNC]


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf, 2147.4836475, -2147.49])
def test_a_target_that_is_not_finite_or_over_int32_is_refused_by_value(drives, bad) -> None:  # type: ignore[no-untyped-def]
    q = np.zeros(6)
    q[3] = bad
    with pytest.raises(ValueError, match="do not fit 0x607A"):
        DriveBus.send_targets(drives, q)
    assert drives._cycle_rows is None  # nothing half-packed goes with the next SYNC


def test_a_sync_alone_when_no_targets_were_packed(drives) -> None:  # type: ignore[no-untyped-def]
    sent: list[tuple[bytes, int, str]] = []
    bus = drives.network.bus
    bus.send_packed = lambda function, rows, count: sent.append((rows, count, function))  # type: ignore[union-attr]
    try:
        DriveBus.send_sync(drives)
        DriveBus.send_targets(drives, np.zeros(6))
        DriveBus.send_sync(drives)
    finally:
        del bus.send_packed  # type: ignore[union-attr]
    (sync_rows, one, function), (cycle_rows, seven, _) = sent
    assert (one, seven, function) == (1, 7, "pdo")
    assert np.frombuffer(sync_rows, dtype=RECORD)["id"].tolist() == [COB_SYNC]
    assert np.frombuffer(cycle_rows, dtype=RECORD)["id"].tolist()[-1] == COB_SYNC
