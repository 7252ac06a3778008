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
from collections.abc import Sequence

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
    """Receive timestamps and SYNC answers per node; :meth:`lost` says who is gone and why.

    Plain lists, not numpy: an arm has at most a few dozen nodes, and this runs on every
    TPDO and every cycle, where a numpy call on six elements costs more than the loop (issue
    22). ``tests/bus/test_loss_watch.py`` holds it to the numpy rule it replaced.
    """

    def __init__(self, n: int = 0, heartbeat_period_ns: int = 100_000_000) -> None:
        self.reset(n, heartbeat_period_ns)

    def reset(self, n: int, heartbeat_period_ns: int) -> None:
        """Every one of ``n`` nodes just heard from (at attach and once the drives stream)."""
        now = time.time()
        self.heartbeat_period_ns = [heartbeat_period_ns] * n
        self._heartbeat_ts = [now] * n
        self._tpdo_ts = [now] * n
        self._newest_heartbeat_ts = self._newest_tpdo_ts = now
        self._answers = [0] * n  # TPDO1s (one per SYNC) per node
        self._answers_at = [[0] * n for _ in range(n)]  # row j: _answers at j's last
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
            answers = self._answers
            answers[j] += 1
            self._answers_at[j] = answers[:]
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
        self, now_ns: int, expected: Sequence[bool], tpdo_timeout_ns: int, cycle_ns: int
    ) -> list[tuple[int, str]]:
        """``(joint, reason)`` of every expected node that is gone (see the module docstring).
        Unplugging a module takes those behind it off the bus in the same instant, so when one
        node is lost, every node half as quiet goes with it."""
        if not expected:
            return []
        all_silent_ns = now_ns - self._any_rx_ns
        syncs = self._syncs_since_rx
        if (
            all_silent_ns > max(ALL_SILENT_S * 1e9, 3 * tpdo_timeout_ns)
            and syncs > ALL_SILENT_SYNCS
        ):
            return [
                (
                    j,
                    f"lost: no frame from any module for {all_silent_ns / 1e6:.0f} ms and "
                    f"{syncs} SYNCs",
                )
                for j, e in enumerate(expected)
                if e
            ]
        newest_pdo, answers = self._newest_tpdo_ts, self._answers
        quiet_ns = max(2.5 * cycle_ns, tpdo_timeout_ns / 2)
        calm_ns = min(quiet_ns, tpdo_timeout_ns)
        taken: list[int] = []  # expected nodes whose TPDOs are quiet, or that are gone
        gone = False
        for j, (e, pdo_ts) in enumerate(zip(expected, self._tpdo_ts, strict=True)):
            # rounded to the nanosecond, as the receive times are floats in seconds
            silent_pdo = round((newest_pdo - pdo_ts) * 1e9)
            if not e or silent_pdo <= calm_ns:
                continue  # the common case: this cycle's TPDO is in
            behind = self._behind(j, answers)
            quiet = silent_pdo > quiet_ns and behind >= MISSED_SYNCS // 2
            timed_out = silent_pdo > tpdo_timeout_ns and behind >= MISSED_SYNCS
            if timed_out or (quiet and self._hb_late(j)):
                gone = True
            elif not quiet:
                continue
            taken.append(j)
        # one is gone: every expected node with quiet TPDOs goes with it
        return [(j, self._reason(j)) for j in taken] if gone else []

    def _behind(self, j: int, answers: list[int]) -> int:
        """SYNCs the most diligent other node answered since node ``j``'s last TPDO1."""
        return max(a - at for a, at in zip(answers, self._answers_at[j], strict=True))

    def _hb_late(self, j: int) -> bool:
        """Node ``j``'s heartbeat is over its timeout behind the newest of the others'."""
        silent_hb = round((self._newest_heartbeat_ts - self._heartbeat_ts[j]) * 1e9)
        return silent_hb > self.heartbeat_period_ns[j] * HEARTBEAT_TIMEOUT_FACTOR

    def _reason(self, j: int) -> str:
        silent_pdo = round((self._newest_tpdo_ts - self._tpdo_ts[j]) * 1e9)
        silent_hb = round((self._newest_heartbeat_ts - self._heartbeat_ts[j]) * 1e9)
        return (
            f"lost: no TPDO for {silent_pdo / 1e6:.0f} ms and {self._behind(j, self._answers)} "
            f"SYNCs, no heartbeat for {silent_hb / 1e6:.0f} ms (period "
            f"{self.heartbeat_period_ns[j] / 1e6:.0f} ms), while the other modules' came"
        )
