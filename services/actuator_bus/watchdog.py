"""Module loss that is true: silence measured between frames, not against a starved clock.

A process starved of CPU (both cores busy, a long JSON parse holding the GIL) reads its CAN
frames late, but in order, and a simulator starved the same way answers a SYNC late. Neither
is a lost module. So a node is lost only when, measured with the CAN interface's own receive
timestamps (python-can's ``Message.timestamp``: the kernel's for SocketCAN):

- its TPDOs have been missing for ``tpdo_timeout`` *while the other nodes' kept coming* (the
  newest TPDO of any node minus its last), **and** the other nodes have answered at least
  :data:`MISSED_SYNCS` SYNCs since its last TPDO: a node whose answer to one SYNC is merely
  late (a thread of a loaded simulator) is not gone; or
- its heartbeat is over :data:`~services.actuator_bus.drives.HEARTBEAT_TIMEOUT_FACTOR` periods
  behind the newest heartbeat of the others, while its TPDOs are quiet too; or
- no frame of any node came for :data:`ALL_SILENT_S` by our monotonic clock *and* over
  :data:`ALL_SILENT_SYNCS` SYNCs that we sent (module 1 and so the whole chain gone: then no
  other node's frames are there to measure against; a starved process sends few SYNCs).
"""

from __future__ import annotations

import time

import numpy as np

__all__ = [
    "ALL_SILENT_S",
    "ALL_SILENT_SYNCS",
    "HEARTBEAT_TIMEOUT_FACTOR",
    "MISSED_SYNCS",
    "LossWatch",
]

#: a heartbeat is lost after this many producer periods (> 1; 2 tolerates a loaded simulator)
HEARTBEAT_TIMEOUT_FACTOR = 2.0
#: no frame at all from any node for this long (s, our monotonic clock): all are lost
ALL_SILENT_S = 0.5
#: ... and over this many SYNCs sent since
ALL_SILENT_SYNCS = 25
#: SYNCs the other nodes answered since a node's last TPDO before it can be lost
MISSED_SYNCS = 10


class LossWatch:
    """Receive timestamps and SYNC answers per node; :meth:`lost` says who is gone and why."""

    def __init__(self, n: int = 0, heartbeat_period_ns: int = 100_000_000) -> None:
        self.reset(n, heartbeat_period_ns)

    def reset(self, n: int, heartbeat_period_ns: int) -> None:
        """Every one of ``n`` nodes just heard from (at attach and once the drives stream)."""
        now = time.time()
        self.heartbeat_period_ns = np.full(n, heartbeat_period_ns, dtype=np.int64)
        self._heartbeat_ts = np.full(n, now)
        self._tpdo_ts = np.full(n, now)
        self._newest_heartbeat_ts = self._newest_tpdo_ts = now
        self._answers = np.zeros(n, dtype=np.int64)  # TPDO1s (one per SYNC) per node
        self._answers_at = np.zeros((n, n), dtype=np.int64)  # row j: _answers at j's last
        self._any_rx_ns = time.monotonic_ns()
        self._syncs_since_rx = 0

    def restart(self) -> None:
        """Heard from everyone just now; the heartbeat periods stay."""
        periods = self.heartbeat_period_ns
        self.reset(len(periods), 0)
        self.heartbeat_period_ns = periods

    # -- frames (the CAN receive thread; SYNCs: the timing thread) ------------------------------
    def on_sync(self) -> None:
        self._syncs_since_rx += 1

    def on_tpdo(self, j: int, timestamp: float, answers_sync: bool) -> None:
        self._tpdo_ts[j] = timestamp
        if timestamp > self._newest_tpdo_ts:
            self._newest_tpdo_ts = timestamp
        if answers_sync:
            self._answers[j] += 1
            self._answers_at[j] = self._answers
        self._any_rx_ns = time.monotonic_ns()
        self._syncs_since_rx = 0

    def on_heartbeat(self, j: int, timestamp: float) -> None:
        self._heartbeat_ts[j] = timestamp
        if timestamp > self._newest_heartbeat_ts:
            self._newest_heartbeat_ts = timestamp
        self._any_rx_ns = time.monotonic_ns()
        self._syncs_since_rx = 0

    # -- the check (the timing thread) ---------------------------------------------------------
    def lost(
        self, now_ns: int, expected: np.ndarray, tpdo_timeout_ns: int, cycle_ns: int
    ) -> list[tuple[int, str]]:
        """``(joint, reason)`` of every expected node that is gone (see the module docstring).
        Unplugging a module takes those behind it off the bus in the same instant, so when one
        node is lost, every node half as quiet goes with it."""
        if not len(expected):
            return []
        silent_hb = np.round((self._newest_heartbeat_ts - self._heartbeat_ts) * 1e9)
        silent_pdo = np.round((self._newest_tpdo_ts - self._tpdo_ts) * 1e9)
        # SYNCs the most diligent other node answered since each node's last TPDO1
        behind = (self._answers[None, :] - self._answers_at).max(axis=1)
        limit = self.heartbeat_period_ns * HEARTBEAT_TIMEOUT_FACTOR
        pdo_quiet = (silent_pdo > max(2.5 * cycle_ns, tpdo_timeout_ns / 2)) & (
            behind >= MISSED_SYNCS // 2
        )
        pdo_gone = (silent_pdo > tpdo_timeout_ns) & (behind >= MISSED_SYNCS)
        # A late heartbeat from a node whose TPDOs still arrive is a starved heartbeat timer.
        lost = ((silent_hb > limit) & pdo_quiet | pdo_gone) & expected
        all_silent_ns = now_ns - self._any_rx_ns
        syncs = self._syncs_since_rx
        if (
            all_silent_ns > max(ALL_SILENT_S * 1e9, 3 * tpdo_timeout_ns)
            and syncs > ALL_SILENT_SYNCS
        ):
            return [
                (
                    int(j),
                    f"lost: no frame from any module for {all_silent_ns / 1e6:.0f} ms and "
                    f"{syncs} SYNCs",
                )
                for j in np.flatnonzero(expected)
            ]
        if lost.any():
            lost |= pdo_quiet & expected
        return [
            (
                int(j),
                f"lost: no TPDO for {silent_pdo[j] / 1e6:.0f} ms and {behind[j]} SYNCs, no "
                f"heartbeat for {silent_hb[j] / 1e6:.0f} ms (period "
                f"{self.heartbeat_period_ns[j] / 1e6:.0f} ms), while the other modules' came",
            )
            for j in np.flatnonzero(lost)
        ]
