"""One exception base per subsystem, all under :class:`MoirsError`.

Every error carries the offending value in its message, and where useful as an
attribute, so that a service can reply with it and a CLI can print it on one line.
"""

from __future__ import annotations

__all__ = [
    "AssemblyError",
    "CanProtocolError",
    "CatalogueError",
    "ChainEmptyError",
    "DHError",
    "MessageError",
    "MoirsError",
    "PlanningError",
    "SequenceError",
]


class MoirsError(Exception):
    """Base class of every error moirs raises on purpose."""


class CatalogueError(MoirsError):
    """A module catalogue data file is malformed or names an unknown part."""


class SequenceError(MoirsError, ValueError):
    """A sequence string does not follow the notation of design.md §1.

    ``token_index`` is 1-based; ``token`` is the offending token text and
    ``position`` its character offset in the input (0-based), when known.
    """

    def __init__(
        self,
        message: str,
        *,
        token: str | None = None,
        token_index: int | None = None,
        position: int | None = None,
    ) -> None:
        super().__init__(message)
        self.token = token
        self.token_index = token_index
        self.position = position


class AssemblyError(MoirsError, ValueError):
    """A sequence breaks an assembly rule (design.md §2).

    ``rule`` is the rule number (1-3) and ``positions`` the 1-based module positions involved.
    """

    def __init__(self, message: str, *, rule: int, positions: tuple[int, ...]) -> None:
        super().__init__(message)
        self.rule = rule
        self.positions = positions


class DHError(MoirsError, ValueError):
    """A DH table is malformed or cannot be built from the catalogue."""


class MessageError(MoirsError, ValueError):
    """A Zenoh payload does not match its message schema."""


class CanProtocolError(MoirsError):
    """A CAN frame or CANopen exchange is malformed or unexpected."""


class PlanningError(MoirsError):
    """A motion cannot be planned; ``kind`` is the error kind of the reply."""

    def __init__(self, kind: str, message: str) -> None:
        super().__init__(message)
        self.kind = kind


class ChainEmptyError(CanProtocolError):
    """Discovery has found no module on the chain (yet); a query gets a ``no_model`` reply."""

    kind = "no_model"
