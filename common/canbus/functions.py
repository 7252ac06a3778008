"""CANopen functions of a CAN identifier, and the python-can filters that select them.

The ``zenoh`` interface carries each function on a key of its own under the channel
(``moirs/{robot}/can/{function}``), so that a bus subscribes only to the functions its
python-can filters can match: discovery, which filters for NMT, EMCY, SDO and LSS, never
receives a PDO. The functions (CiA 301 pre-defined connection set, CiA 305 for LSS):

=========  ===================================================================
``nmt``    0x000 NMT commands, 0x700-0x77F heartbeat and boot-up
``emcy``   0x081-0x0FF emergency
``pdo``    0x080 SYNC and 0x180-0x57F PDOs: the cycle (the SYNC travels with its RPDOs)
``sdo``    0x580-0x67F SDO responses and requests
``lss``    0x7E4-0x7E5 LSS
``other``  everything else: TIME, unassigned ids, extended ids, error frames
=========  ===================================================================
"""

from __future__ import annotations

from collections.abc import Iterable

import can
import numpy as np

__all__ = [
    "FUNCTIONS",
    "FUNCTION_OF_ID",
    "filters_for",
    "function_of",
    "functions_for_filters",
]

FUNCTIONS = ("nmt", "emcy", "pdo", "sdo", "lss", "other")
_RANGES: dict[str, tuple[tuple[int, int], ...]] = {
    "nmt": ((0x000, 0x000), (0x700, 0x77F)),
    "emcy": ((0x081, 0x0FF),),
    "pdo": ((0x080, 0x080), (0x180, 0x57F)),
    "sdo": ((0x580, 0x67F),),
    "lss": ((0x7E4, 0x7E5),),
}
_OTHER = FUNCTIONS.index("other")
_STD_IDS = 1 << 11


def _table() -> np.ndarray:
    table = np.full(_STD_IDS, _OTHER, dtype=np.uint8)
    for name, ranges in _RANGES.items():
        for lo, hi in ranges:
            table[lo : hi + 1] = FUNCTIONS.index(name)
    table.setflags(write=False)
    return table


#: function index (into :data:`FUNCTIONS`) of every standard identifier
FUNCTION_OF_ID = _table()


def function_of(can_id: int, extended: bool = False, error: bool = False) -> str:
    """The function key of one frame."""
    if extended or error or not 0 <= can_id < _STD_IDS:
        return "other"
    return FUNCTIONS[FUNCTION_OF_ID[can_id]]


def _blocks(lo: int, hi: int) -> list[tuple[int, int]]:
    """``(can_id, can_mask)`` pairs whose 11-bit matches are exactly ``lo..hi``."""
    out = []
    while lo <= hi:
        size = lo & -lo if lo else _STD_IDS
        while size > hi - lo + 1:
            size //= 2
        out.append((lo, (_STD_IDS - 1) & ~(size - 1)))
        lo += size
    return out


def filters_for(*functions: str) -> can.typechecking.CanFilters:
    """python-can filters matching exactly the frames of ``functions`` (names of
    :data:`FUNCTIONS`); ValueError naming an unknown one."""
    filters: list[can.typechecking.CanFilter] = []
    for name in functions:
        if name not in FUNCTIONS:
            raise ValueError(f"CAN function {name!r} is unknown (expected one of {FUNCTIONS})")
        if name == "other":
            raise ValueError("the 'other' CAN function has no exact filter; use no filter")
        for lo, hi in _RANGES[name]:
            filters += [
                {"can_id": can_id, "can_mask": mask, "extended": False}
                for can_id, mask in _blocks(lo, hi)
            ]
    return filters


def functions_for_filters(filters: Iterable[can.typechecking.CanFilter] | None) -> set[str]:
    """The functions whose frames some filter can match; all of them without filters."""
    if not filters:
        return set(FUNCTIONS)
    ids = np.arange(_STD_IDS)
    found: set[str] = set()
    for flt in filters:
        can_id, mask = int(flt["can_id"]), int(flt["can_mask"])
        extended = flt.get("extended")
        if extended is not False:
            found.add("other")
        if extended is not True:
            matching = ((ids ^ can_id) & mask) == 0
            found.update(FUNCTIONS[i] for i in np.unique(FUNCTION_OF_ID[matching]))
    return found
