"""The JSON messages of design.md §3, one frozen dataclass per message.

In rooms by concern: :mod:`.record` (the base classes), :mod:`.chain` (the chain and its
model), :mod:`.motion` (scene, plans, trajectories, joint states) and :mod:`.status`
(answers and states); every name is importable from here, as before the split.

Each message class names its schema (``common/fabric/schemas/{SCHEMA}.json``);
:meth:`Message.from_json`
validates a received payload against it and raises :class:`~common.fabric.exceptions.MessageError`
naming the bad value. Field names are a public contract: fields may be added, never renamed.
Fields a receiver does not know are kept in ``extra`` and sent on unchanged, so an older
service passes newer fields through.

Lists arrive as tuples, so that a message stays immutable.

Each message type has a size limit, ``MAX_BYTES``: a larger payload is refused before it is
decoded (:meth:`Message.check_size`), so that a flood of huge payloads costs a length test
each. The limits are documented in docs/keys-and-messages.md.
"""

from __future__ import annotations

from collections.abc import Mapping

from common.fabric import keys
from common.fabric.messages.chain import ModelInfo, Module, Plug, Sequence, Unplug
from common.fabric.messages.motion import (
    Goal,
    JointState,
    Obstacle,
    PlanRequest,
    Pose,
    Scene,
    Stop,
    Trajectory,
    TrajectoryPoint,
)
from common.fabric.messages.record import JSON_ENCODING, Message, Record
from common.fabric.messages.status import (
    ERROR_KINDS,
    SERVICE_STATES,
    STATES,
    Ack,
    ErrorReply,
    LivelinessChange,
    ServiceStatus,
    Status,
)

__all__ = [
    "ERROR_KINDS",
    "JSON_ENCODING",
    "MESSAGE_TYPES",
    "SERVICE_STATES",
    "STATES",
    "Ack",
    "ErrorReply",
    "Goal",
    "JointState",
    "LivelinessChange",
    "Message",
    "ModelInfo",
    "Module",
    "Obstacle",
    "PlanRequest",
    "Plug",
    "Pose",
    "Record",
    "Scene",
    "Sequence",
    "ServiceStatus",
    "Status",
    "Stop",
    "Trajectory",
    "TrajectoryPoint",
    "Unplug",
    "message_type_for_key",
]

#: key suffix (after ``moirs/{robot}/``) -> the message type put on it
MESSAGE_TYPES: Mapping[str, type[Message]] = {
    "discovery/sequence": Sequence,
    "model/info": ModelInfo,
    "scene": Scene,
    "bus/trajectory": Trajectory,
    "bus/accepted": Trajectory,
    "bus/stop": Stop,
    "bus/joint_states": JointState,
    "bus/status": Status,
    "sim/plug": Plug,
    "sim/unplug": Unplug,
}


def message_type_for_key(key: str) -> type[Message] | None:
    """The message type put on a concrete moirs key, or None (XML, CAN, unknown keys)."""
    parts = keys.split(key)
    if parts is None:
        return None
    suffix = parts[1]
    if suffix.startswith("alive/") or suffix.startswith("modules/"):
        return LivelinessChange
    if suffix.startswith("status/"):
        return ServiceStatus
    return MESSAGE_TYPES.get(suffix)
