"""Bus load is physics: frame lengths and the load a CiA 402 cycle puts on a classic CAN bus.

A classic base frame (11-bit id) with ``n`` data bytes has ``47 + 8n`` bits plus stuff bits; the
worst case adds ``(34 + 8n - 1) // 4`` of them (Davis et al., 2007). Loads here use the worst
case, so a rate that fits here fits on any bus. Run ``python -m common.canbus.busload`` for the
table of docs/can-protocol.md.
"""

from __future__ import annotations

from dataclasses import dataclass

from common.canbus.objects import PDO_MAPS

__all__ = [
    "BITRATE",
    "CycleLoad",
    "cycle_load",
    "fd_cycle_time_us",
    "fd_frame_time_us",
    "frame_bits",
    "frames_per_second",
    "load_table",
]

BITRATE = 1_000_000  #: bit/s of the classic CAN bus moirs sizes against
_INTERFRAME_BITS = 3


def frame_bits(dlc: int, *, worst_case: bool = True) -> int:
    """Bits on the wire for a base-format data frame with ``dlc`` bytes, with inter-frame space."""
    if not 0 <= dlc <= 8:
        raise ValueError(f"a classic CAN frame carries 0..8 data bytes, got dlc={dlc}")
    stuffing = (34 + 8 * dlc - 1) // 4 if worst_case else 0
    return 44 + 8 * dlc + stuffing + _INTERFRAME_BITS


def frames_per_second(dlc: int = 8, bitrate: int = BITRATE) -> float:
    """How many back-to-back frames of ``dlc`` bytes the bus carries per second."""
    return bitrate / frame_bits(dlc)


@dataclass(frozen=True, slots=True)
class CycleLoad:
    rate_hz: int
    joints: int
    frames_per_cycle: int
    bits_per_cycle: int

    @property
    def frames_per_second(self) -> int:
        return self.frames_per_cycle * self.rate_hz

    @property
    def load(self) -> float:
        """Fraction of a 1 Mbit/s bus; above 1.0 the cycle does not fit."""
        return self.bits_per_cycle * self.rate_hz / BITRATE

    @property
    def cycle_time_us(self) -> float:
        return self.bits_per_cycle / BITRATE * 1e6


def cycle_load(rate_hz: int, joints: int) -> CycleLoad:
    """One SYNC, then per joint RPDO1 (target) in, TPDO1 and TPDO2 (feedback) out."""
    per_joint = [PDO_MAPS[name].dlc for name in ("RPDO1", "TPDO1", "TPDO2")]
    frames = 1 + joints * len(per_joint)
    bits = frame_bits(0) + joints * sum(frame_bits(dlc) for dlc in per_joint)
    return CycleLoad(rate_hz, joints, frames, bits)


def load_table(rates: tuple[int, ...] = (100, 250, 500, 1000), max_joints: int = 6) -> str:
    """Markdown table: frames per cycle and bus load for each rate and joint count."""
    header = "| joints | frames/cycle | bits/cycle | " + " | ".join(f"{r} Hz" for r in rates)
    lines = [header + " |", "|---" * (3 + len(rates)) + "|"]
    for n in range(1, max_joints + 1):
        loads = [cycle_load(r, n) for r in rates]
        cells = [
            f"{c.frames_per_second} f/s, {c.load:.0%}" + (" ✗" if c.load > 1 else "") for c in loads
        ]
        lines.append(
            f"| {n} | {loads[0].frames_per_cycle} | {loads[0].bits_per_cycle} | "
            + " | ".join(cells)
            + " |"
        )
    return "\n".join(lines)


_FD_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)


def fd_frame_time_us(nbytes: int, data_bitrate: int, bitrate: int = BITRATE) -> float:
    """Worst-case time on the wire of a CAN FD base frame carrying ``nbytes`` (rounded up to
    an FD length), bit rate switched to ``data_bitrate`` (ISO 11898-1:2015): 17 arbitration
    bits (SOF to BRS) and 13 after the CRC (delimiter, ACK, EOF, 3 of inter-frame space) at the
    nominal rate; ESI, DLC, the data, the stuff count and CRC-17/21 with their fixed stuff
    bits, and the data's worst-case dynamic stuffing, at the data rate."""
    length = next((n for n in _FD_LENGTHS if n >= nbytes), None)
    if length is None:
        raise ValueError(f"a CAN FD frame carries 0..64 data bytes, got {nbytes}")
    crc = 17 if length <= 16 else 21
    data_bits = 1 + 4 + 8 * length
    data_phase = data_bits + (data_bits - 1) // 4 + 4 + crc + (4 + crc + 3) // 4
    nominal = 17 + 16 // 4 + 13
    return nominal / bitrate * 1e6 + data_phase / data_bitrate * 1e6


def fd_cycle_time_us(joints: int, data_bitrate: int) -> float:
    """One CSP cycle on CAN FD: the SYNC (classic), one master frame with every joint's 32-bit
    target, one 12-byte frame per joint back (position, velocity, torque, statusword)."""
    return (
        frame_bits(0) / BITRATE * 1e6
        + fd_frame_time_us(4 * joints, data_bitrate)
        + joints * fd_frame_time_us(12, data_bitrate)
    )


if __name__ == "__main__":
    print(load_table())
    print(f"\n8-byte frames/s at 1 Mbit/s (worst-case stuffing): {frames_per_second(8):.0f}")
    for data_rate in (2_000_000, 5_000_000):
        t = fd_cycle_time_us(6, data_rate)
        print(
            f"CAN FD, 6 joints, data phase {data_rate / 1e6:g} Mbit/s: {t:.0f} µs per cycle, "
            f"{t / 1e3:.0%} of a 1 kHz cycle"
        )
