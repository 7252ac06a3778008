"""ROS 2 message types the bridge speaks: definitions, CDR and type hashes, all from rosbags.

rosbags' ROS 2 Jazzy typestore is the one source of message definitions: CDR (de)serialization,
the RIHS01 type hashes in rmw_zenoh's key expressions and liveliness tokens, and the ``.msg``
files shipped in ``interfaces/<package>/msg/<Type>.msg`` (for tools that read ``.msg`` files,
such as zenoh-ros2-sdk, which would otherwise try to ``git clone`` them). Nothing is
downloaded at run time; :func:`write_msg_files` regenerates the shipped files and a test
checks that they still match the typestore.

What the Jazzy typestore lacks (``control_msgs``, the ``.srv`` of ``action_msgs``) is shipped
as the released files themselves, with their package's LICENSE (:data:`SOURCES`), and
registered in the typestore with the types rosidl derives from them (:mod:`.derived`).
"""

from __future__ import annotations

import copy
import functools
import re
from pathlib import Path
from typing import Any

from rosbags.typesys import Stores, get_typestore
from rosbags.typesys.base import Nodetype
from rosbags.typesys.store import Typestore

from services.ros2_bridge import derived

__all__ = [
    "CANCEL_GOAL",
    "FOLLOW_JOINT_TRAJECTORY",
    "GOAL_STATUS_ARRAY",
    "INTERFACES_DIR",
    "JOINT_STATE",
    "JOINT_TRAJECTORY",
    "SOURCES",
    "STRING",
    "TF_MESSAGE",
    "TOPIC_TYPES",
    "deserialize",
    "msg_file_text",
    "serialize",
    "type_hash",
    "typestore",
    "write_msg_files",
    "zenoh_ros2_sdk_registry",
]

JOINT_STATE = "sensor_msgs/msg/JointState"
STRING = "std_msgs/msg/String"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"
JOINT_TRAJECTORY = "trajectory_msgs/msg/JointTrajectory"
FOLLOW_JOINT_TRAJECTORY = "control_msgs/action/FollowJointTrajectory"
GOAL_STATUS_ARRAY = "action_msgs/msg/GoalStatusArray"
CANCEL_GOAL = "action_msgs/srv/CancelGoal"
#: every ROS 2 type on a bridge topic (the action's feedback and status included)
TOPIC_TYPES = (
    JOINT_STATE,
    STRING,
    TF_MESSAGE,
    JOINT_TRAJECTORY,
    GOAL_STATUS_ARRAY,
    f"{FOLLOW_JOINT_TRAJECTORY}_FeedbackMessage",
)
#: released interface files shipped as they are (control_msgs 5.8.0, the Jazzy branch, and
#: rcl_interfaces 2.0.2 for action_msgs), each package with its LICENSE; messages first
SOURCES = (
    "control_msgs/msg/JointTolerance.msg",
    "control_msgs/msg/JointComponentTolerance.msg",
    "control_msgs/action/FollowJointTrajectory.action",
    "action_msgs/srv/CancelGoal.srv",
)
#: the shipped ``.msg`` files, laid out as ``<package>/msg/<Type>.msg``
INTERFACES_DIR = Path(__file__).with_name("interfaces")
_SEPARATOR = re.compile(r"^={80}\nMSG: (\S+)\n", re.MULTILINE)


@functools.cache
def _source_texts() -> dict[str, str]:
    texts: dict[str, str] = {}
    for relative in SOURCES:
        texts |= derived.file_texts(INTERFACES_DIR, relative)
    return texts


@functools.cache
def typestore() -> Typestore:
    """rosbags' ROS 2 Jazzy typestore with :data:`SOURCES` registered (built once)."""
    store = get_typestore(Stores.ROS2_JAZZY)
    store.register(derived.parse(_source_texts()))
    return store


def _char_as_uint8(desc: Any) -> Any:
    if isinstance(desc, tuple) and desc and desc[0] == Nodetype.BASE and desc[1][0] == "char":
        return (Nodetype.BASE, ("uint8", desc[1][1]))
    if isinstance(desc, tuple) and desc and desc[0] in (Nodetype.ARRAY, Nodetype.SEQUENCE):
        return (desc[0], (_char_as_uint8(desc[1][0]), desc[1][1]))
    return desc


@functools.cache
def _hashing_store() -> Typestore:
    """The typestore as rosidl hashes it: a ``.msg`` ``char`` is a ``uint8``.

    rosidl turns ``char`` into ``uint8`` on its way to IDL, before the type description is
    made; rosbags keeps it a char, which changes the hash of every type that holds
    ``service_msgs/ServiceEventInfo`` (``char[16] client_gid``), so of every service.
    """
    store = copy.copy(typestore())
    store.fielddefs = {
        name: (consts, [(field, _char_as_uint8(desc)) for field, desc in fields])
        for name, (consts, fields) in typestore().fielddefs.items()
    }
    return store


def serialize(message: Any, msgtype: str) -> bytes:
    """CDR (little endian, with its encapsulation header) of a typestore message object."""
    return bytes(typestore().serialize_cdr(message, msgtype))


def deserialize(data: bytes | memoryview, msgtype: str) -> Any:
    return typestore().deserialize_cdr(bytes(data), msgtype)


@functools.cache
def type_hash(msgtype: str) -> str:
    """``RIHS01_<sha256>`` of a type, as in rmw_zenoh key expressions (REP 2011)."""
    return str(_hashing_store().hash_rihs01(msgtype))


def _full_name(short: str) -> str:
    package, name = short.split("/")
    return f"{package}/msg/{name}"


def msg_file_text(msgtype: str) -> dict[str, str]:
    """``{type: .msg text}`` of ``msgtype`` and every type it uses (one file per type).

    A type rosidl derives from a shipped ``.srv``/``.action`` gets the text it is made of;
    one of :data:`SOURCES` is left out (it is shipped as released).
    """
    sources = _source_texts()
    if "/msg/" not in msgtype:
        out = {msgtype: sources[msgtype]}
        for _, desc in typestore().fielddefs[msgtype][1]:
            while desc[0] in (Nodetype.ARRAY, Nodetype.SEQUENCE):
                desc = desc[1][0]
            if desc[0] == Nodetype.NAME:
                out |= msg_file_text(desc[1])
        return out
    if msgtype in sources:
        return {}
    text, _ = typestore().generate_msgdef(msgtype, ros_version=2)
    parts = _SEPARATOR.split(text)
    out = {msgtype: parts[0].rstrip("\n") + "\n"}
    for short, body in zip(parts[1::2], parts[2::2], strict=True):
        if _full_name(short) not in sources:
            out[_full_name(short)] = body.rstrip("\n") + "\n"
    return out


def write_msg_files(
    root: Path = INTERFACES_DIR, types: tuple[str, ...] = TOPIC_TYPES
) -> list[Path]:
    """Write ``root/<package>/<msg|action|srv>/<Type>.msg`` for ``types`` and their dependencies."""
    written = []
    for msgtype in types:
        for name, text in msg_file_text(msgtype).items():
            package, kind, short = name.split("/")
            path = root / package / kind / f"{short}.msg"
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(text)
            written.append(path)
    return sorted(set(written))


def zenoh_ros2_sdk_registry() -> Any:
    """Point zenoh-ros2-sdk's message registry at the shipped ``.msg`` files, and return it.

    Call it before the sdk's first publisher or subscriber (its registry is made once, by the
    first call); otherwise the sdk looks in ``site-packages/messages`` and then tries to
    ``git clone`` the definitions. Raises ``RuntimeError`` if the sdk already uses another
    folder.
    """
    from zenoh_ros2_sdk import message_registry

    registry = message_registry.get_registry(str(INTERFACES_DIR))
    if Path(registry.messages_dir) != INTERFACES_DIR:
        raise RuntimeError(
            f"zenoh-ros2-sdk already reads message definitions from {registry.messages_dir}, "
            f"not {INTERFACES_DIR}: call zenoh_ros2_sdk_registry() before using the sdk"
        )
    return registry


if __name__ == "__main__":  # regenerate the shipped files
    for p in write_msg_files():
        print(p)
