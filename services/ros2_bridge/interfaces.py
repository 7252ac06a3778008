"""ROS 2 message types the bridge speaks: definitions, CDR and type hashes, all from rosbags.

rosbags' ROS 2 Jazzy typestore is the one source of message definitions: CDR (de)serialization,
the RIHS01 type hashes in rmw_zenoh's key expressions and liveliness tokens, and the ``.msg``
files shipped in ``interfaces/<package>/msg/<Type>.msg`` (for tools that read ``.msg`` files,
such as zenoh-ros2-sdk, which would otherwise try to ``git clone`` them). Nothing is
downloaded at run time; :func:`write_msg_files` regenerates the shipped files and a test
checks that they still match the typestore.
"""

from __future__ import annotations

import functools
import re
from pathlib import Path
from typing import Any

from rosbags.typesys import Stores, get_typestore
from rosbags.typesys.store import Typestore

__all__ = [
    "INTERFACES_DIR",
    "JOINT_STATE",
    "JOINT_TRAJECTORY",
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
#: every ROS 2 type on a bridge topic
TOPIC_TYPES = (JOINT_STATE, STRING, TF_MESSAGE, JOINT_TRAJECTORY)
#: the shipped ``.msg`` files, laid out as ``<package>/msg/<Type>.msg``
INTERFACES_DIR = Path(__file__).with_name("interfaces")
_SEPARATOR = re.compile(r"^={80}\nMSG: (\S+)\n", re.MULTILINE)


@functools.cache
def typestore() -> Typestore:
    """rosbags' ROS 2 Jazzy typestore (built once)."""
    return get_typestore(Stores.ROS2_JAZZY)


def serialize(message: Any, msgtype: str) -> bytes:
    """CDR (little endian, with its encapsulation header) of a typestore message object."""
    return bytes(typestore().serialize_cdr(message, msgtype))


def deserialize(data: bytes | memoryview, msgtype: str) -> Any:
    return typestore().deserialize_cdr(bytes(data), msgtype)


@functools.cache
def type_hash(msgtype: str) -> str:
    """``RIHS01_<sha256>`` of a type, as in rmw_zenoh key expressions (REP 2011)."""
    return str(typestore().hash_rihs01(msgtype))


def _full_name(short: str) -> str:
    package, name = short.split("/")
    return f"{package}/msg/{name}"


def msg_file_text(msgtype: str) -> dict[str, str]:
    """``{type: .msg text}`` of ``msgtype`` and every type it uses (one file per type)."""
    text, _ = typestore().generate_msgdef(msgtype, ros_version=2)
    parts = _SEPARATOR.split(text)
    out = {msgtype: parts[0].rstrip("\n") + "\n"}
    for short, body in zip(parts[1::2], parts[2::2], strict=True):
        out[_full_name(short)] = body.rstrip("\n") + "\n"
    return out


def write_msg_files(
    root: Path = INTERFACES_DIR, types: tuple[str, ...] = TOPIC_TYPES
) -> list[Path]:
    """Write ``root/<package>/msg/<Type>.msg`` for ``types`` and their dependencies."""
    written = []
    for msgtype in types:
        for name, text in msg_file_text(msgtype).items():
            package, _, short = name.split("/")
            path = root / package / "msg" / f"{short}.msg"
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
