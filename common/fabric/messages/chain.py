"""The chain and its model: what discovery found (:class:`Sequence` of :class:`Module`), what
modelgen made of it (:class:`ModelInfo`), and the simulator's :class:`Plug` and :class:`Unplug`."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, ClassVar

from common.fabric.exceptions import MessageError
from common.fabric.messages.record import Message, Record, _same_length

__all__ = ["ModelInfo", "Module", "Plug", "Sequence", "Unplug"]


@dataclass(frozen=True)
class Module(Record):
    position: int
    node_id: int
    kind: str
    unit: int
    pivot: float
    port: float
    serial: str


@dataclass(frozen=True)
class Sequence(Message):
    SCHEMA: ClassVar[str] = "sequence"
    MAX_BYTES: ClassVar[int] = 256 * 1024
    NESTED: ClassVar[Mapping[str, type[Record]]] = {"modules": Module}
    sequence: str
    model_id: str
    modules: tuple[Module, ...] = ()
    #: why the chain changed since discovery's last sequence, in words, one item per event
    #: ("module 3 L1 plugged", "module 2 lost: no heartbeat for 0.3 s"); ``moirs up`` prints it
    changes: tuple[str, ...] = ()

    def check(self) -> None:
        positions = [m.position for m in self.modules]
        if positions != list(range(1, len(positions) + 1)):
            raise MessageError(
                f"{self.title()}: module positions {positions} must be 1, 2, ... in order"
            )


@dataclass(frozen=True)
class ModelInfo(Message):
    """``limits`` and ``static_torque_margins`` per joint, ``masses`` in kg per body."""

    SCHEMA: ClassVar[str] = "model_info"
    MAX_BYTES: ClassVar[int] = 1024 * 1024
    model_id: str
    dof: int
    joint_names: tuple[str, ...]
    sequence: str | None = None
    limits: tuple[Mapping[str, Any], ...] | None = None
    masses: tuple[float, ...] | None = None
    static_torque_margins: tuple[Any, ...] | None = None

    def check(self) -> None:
        _same_length(self.title(), "degree of freedom", self.dof, joint_names=self.joint_names)


@dataclass(frozen=True)
class Plug(Message):
    SCHEMA: ClassVar[str] = "plug"
    MAX_BYTES: ClassVar[int] = 1024
    unit: str


@dataclass(frozen=True)
class Unplug(Message):
    SCHEMA: ClassVar[str] = "unplug"
    MAX_BYTES: ClassVar[int] = 1024
    position: int
