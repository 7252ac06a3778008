"""Answers and states: a service's :class:`ErrorReply` and :class:`Ack`, the bus's
:class:`Status`, each service's :class:`ServiceStatus`, and the recorder's
:class:`LivelinessChange`."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar, Self

from common.fabric.messages.record import Message

__all__ = [
    "ERROR_KINDS",
    "SERVICE_STATES",
    "STATES",
    "Ack",
    "ErrorReply",
    "LivelinessChange",
    "ServiceStatus",
    "Status",
]

ERROR_KINDS = (
    "bad_request",
    "unreachable",
    "start_in_collision",
    "goal_in_collision",
    "timeout",
    "no_model",
    "stale_model",
    "internal",
)
STATES = ("idle", "executing", "stopping", "fault")
#: a service's state on the current model (``moirs/{robot}/status/{service}``)
SERVICE_STATES = ("waiting", "loading", "ready", "fault")


@dataclass(frozen=True)
class ErrorReply(Message):
    """Sent as ``{"error": {"kind": ..., "message": ...}}``; ``kind`` is one of ``KINDS``."""

    SCHEMA: ClassVar[str] = "error_reply"
    KINDS: ClassVar[tuple[str, ...]] = ERROR_KINDS
    kind: str
    message: str

    def to_dict(self) -> dict[str, Any]:
        return {"error": {**self.extra, "kind": self.kind, "message": self.message}}

    @classmethod
    def _from_valid(cls, obj: Mapping[str, Any]) -> Self:
        error = dict(obj["error"])
        return cls(kind=error.pop("kind"), message=error.pop("message"), extra=error)


@dataclass(frozen=True)
class Status(Message):
    """``model_id`` is empty while no model is loaded."""

    SCHEMA: ClassVar[str] = "status"
    STATES: ClassVar[tuple[str, ...]] = STATES
    state: str
    reason: str = ""
    model_id: str = ""


@dataclass(frozen=True)
class ServiceStatus(Message):
    """One service's state on the current model, put on ``moirs/{robot}/status/{service}``.

    ``since_ns`` is wall-clock time (ns since the Unix epoch) when ``state`` began;
    ``model_id`` is None while ``waiting`` for a model.
    """

    SCHEMA: ClassVar[str] = "service_status"
    STATES: ClassVar[tuple[str, ...]] = SERVICE_STATES
    service: str
    state: str
    model_id: str | None
    since_ns: int
    reason: str = ""
    details: Mapping[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        out = super().to_dict()
        out["model_id"] = self.model_id  # null is meaningful here: no model yet
        return out


@dataclass(frozen=True)
class Ack(Message):
    """The owner's answer to a command sent as a query: ``accepted`` or ``refused``."""

    SCHEMA: ClassVar[str] = "ack"
    RESULTS: ClassVar[tuple[str, ...]] = ("accepted", "refused")
    result: str
    reason: str = ""
    details: Mapping[str, Any] = field(default_factory=dict)

    @property
    def accepted(self) -> bool:
        return self.result == "accepted"


@dataclass(frozen=True)
class LivelinessChange(Message):
    """What the recorder logs, on the token's own key, when a liveliness token comes or goes."""

    SCHEMA: ClassVar[str] = "liveliness"
    MAX_BYTES: ClassVar[int] = 4096
    key: str
    alive: bool
