"""``moirs export --ros2 REC.mcap OUT/``: a moirs recording as a rosbag2 (MCAP storage, CDR).

The bag holds the bridge's topics for the whole recording, each message at the log time it
has in the recording (rosbag2's receive time):

| topic | from the recording's |
|---|---|
| ``/joint_states`` | ``bus/joint_states`` |
| ``/tf`` | ``bus/joint_states`` and the URDF in force at that time |
| ``/tf_static``, ``/robot_description`` | ``model/urdf`` (offered transient local) |
| ``/moirs/status`` | ``bus/status`` (the JSON text) |
| ``/moirs/joint_trajectory`` | ``bus/trajectory`` |

Types and definitions come from rosbags' ROS 2 Jazzy typestore, so ``ros2 bag info`` and
rosbags read it back with the same types. A payload that does not decode is skipped and
counted, never fatal.
"""

from __future__ import annotations

import json
import logging
import shutil
from collections import Counter
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from mcap.exceptions import McapError
from mcap.records import Channel, Message
from mcap.stream_reader import StreamReader
from rosbags.interfaces import (
    Qos,
    QosDurability,
    QosHistory,
    QosLiveliness,
    QosReliability,
    QosTime,
)
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.rosbag2.errors import WriterError

from common.fabric import keys
from common.fabric.exceptions import MessageError, MoirsError
from common.fabric.messages import JointState, Trajectory
from services.ros2_bridge import convert, interfaces
from services.ros2_bridge.cdr_batch import CdrLayout, moving_quaternions
from services.ros2_bridge.frames import (
    LinkTree,
    Transform,
    joint_transforms,
    link_tree,
    quaternion_xyzw,
    static_transforms,
)

__all__ = ["ExportError", "ExportStats", "export_rosbag2"]

log = logging.getLogger("moirs.export")

_PROGRESS_EVERY = 4096  # records between two on_progress calls (a few ms of work)

_NS = 1_000_000_000
#: joint states rendered together (one numpy pass per batch)
_BATCH = 4096

_INFINITE = QosTime(sec=2147483647, nsec=4294967295)
_VOLATILE = Qos(
    QosHistory.KEEP_LAST, 10, QosReliability.RELIABLE, QosDurability.VOLATILE,
    _INFINITE, _INFINITE, QosLiveliness.AUTOMATIC, _INFINITE, False,
)  # fmt: skip
_LATCHED = Qos(
    QosHistory.KEEP_LAST, 1, QosReliability.RELIABLE, QosDurability.TRANSIENT_LOCAL,
    _INFINITE, _INFINITE, QosLiveliness.AUTOMATIC, _INFINITE, False,
)  # fmt: skip
#: topic -> (type, offered QoS)
TOPICS: dict[str, tuple[str, Qos]] = {
    "/joint_states": (interfaces.JOINT_STATE, _VOLATILE),
    "/tf": (interfaces.TF_MESSAGE, _VOLATILE),
    "/tf_static": (interfaces.TF_MESSAGE, _LATCHED),
    "/robot_description": (interfaces.STRING, _LATCHED),
    "/moirs/status": (interfaces.STRING, _LATCHED),
    "/moirs/joint_trajectory": (interfaces.JOINT_TRAJECTORY, _VOLATILE),
}


class ExportError(MoirsError, ValueError):
    """The recording cannot be read or the output cannot be written."""


@dataclass
class ExportStats:
    """Messages written per ROS 2 topic, and recorded samples skipped (undecodable)."""

    messages: Counter[str] = field(default_factory=Counter)
    skipped: int = 0

    @property
    def total(self) -> int:
        return sum(self.messages.values())


class _Bag:
    """The bag being written; joint states wait in a batch until something else comes."""

    def __init__(self, writer: Writer, stats: ExportStats) -> None:
        self.stats = stats
        self._writer = writer
        self._connections = {
            topic: writer.add_connection(
                topic, msgtype, typestore=interfaces.typestore(), offered_qos_profiles=[qos]
            )
            for topic, (msgtype, qos) in TOPICS.items()
        }
        self.tree: LinkTree | None = None
        self._tf: _TfLayout | None = None
        self._batch: list[tuple[int, JointState]] = []
        self._batch_key: tuple[Any, ...] | None = None
        self._layouts: dict[tuple[Any, ...], CdrLayout] = {}

    def write(self, topic: str, message: Any, time_ns: int) -> None:
        self.flush()  # keep log-time order across topics
        data = interfaces.serialize(message, TOPICS[topic][0])
        self._write_bytes(topic, data, time_ns)

    def _write_bytes(self, topic: str, data: bytes, time_ns: int) -> None:
        self._writer.write(self._connections[topic], time_ns, data)
        self.stats.messages[topic] += 1

    def joint_states(self, data: bytes, time_ns: int) -> None:
        message = convert.decode_joint_state(data)
        key = (message.name, len(message.velocity), len(message.effort))
        if key != self._batch_key or len(self._batch) >= _BATCH:
            self.flush()
            self._batch_key = key
        self._batch.append((time_ns, message))

    def flush(self) -> None:
        if not self._batch:
            return
        batch, self._batch = self._batch, []
        assert self._batch_key is not None
        names, nv, ne = self._batch_key
        n = len(names)
        layout = self._layouts.get(self._batch_key)
        if layout is None:
            layout = self._layouts[self._batch_key] = _joint_state_layout(names, nv, ne)
        numbers = np.array(
            [(*m.position, *m.velocity, *m.effort) for _, m in batch], dtype=float
        ).reshape(len(batch), n + nv + ne)
        stamps = np.array([m.stamp_ns for _, m in batch], dtype=np.int64)
        stamp_ints = np.stack(np.divmod(stamps, _NS), axis=1)
        states = layout.render(numbers, stamp_ints)
        transforms: list[bytes] | None = None
        if self._tf is not None:
            try:
                transforms = self._tf.render(names, numbers[:, :n], stamp_ints)
            except MessageError as exc:
                self.stats.skipped += len(batch)
                log.warning("no /tf for %d joint states: %s", len(batch), exc)
        for i, (time_ns, _) in enumerate(batch):
            self._write_bytes("/joint_states", states[i], time_ns)
            if transforms is not None:
                self._write_bytes("/tf", transforms[i], time_ns)

    def urdf(self, data: bytes, time_ns: int) -> None:
        text = data.decode()
        tree = link_tree(text)
        self.flush()
        self.tree, self._tf = tree, _TfLayout(tree)
        self.write("/robot_description", convert.string(text), time_ns)
        self.write("/tf_static", convert.tf_message(static_transforms(tree), time_ns), time_ns)

    def status(self, data: bytes, time_ns: int) -> None:
        json.loads(data)
        self.write("/moirs/status", convert.string(data.decode()), time_ns)

    def trajectory(self, data: bytes, time_ns: int) -> None:
        message = Trajectory.from_json(data)
        self.write("/moirs/joint_trajectory", convert.joint_trajectory(message, time_ns), time_ns)


def _joint_state_layout(names: tuple[str, ...], nv: int, ne: int) -> CdrLayout:
    n = len(names)

    def build(floats: Sequence[float], ints: Sequence[int]) -> Any:
        message = JointState(0, names, tuple(floats[:n]),
                             tuple(floats[n : n + nv]), tuple(floats[n + nv :]))  # fmt: skip
        ros = convert.joint_state(message)
        ros.header.stamp.sec, ros.header.stamp.nanosec = ints[0], ints[1]
        return ros

    return CdrLayout(interfaces.JOINT_STATE, build, n + nv + ne, 2)


class _TfLayout:
    """``/tf`` of one URDF's moving joints, for a batch of joint positions."""

    def __init__(self, tree: LinkTree) -> None:
        self.tree = tree
        self.joints = [j for j in tree.joints if j.moving]
        # the transforms' constant parts, from the model at q = 0
        self.rest = joint_transforms(tree, {j.name: 0.0 for j in self.joints})

        def build(floats: Sequence[float], ints: Sequence[int]) -> Any:
            transforms = [
                Transform(
                    t.parent,
                    t.child,
                    (floats[7 * k], floats[7 * k + 1], floats[7 * k + 2]),
                    (floats[7 * k + 3], floats[7 * k + 4], floats[7 * k + 5], floats[7 * k + 6]),
                )
                for k, t in enumerate(self.rest)
            ]
            # every transform has its own header stamp: ints 2k, 2k+1
            message = convert.tf_message(transforms, 0)
            for k, stamped in enumerate(message.transforms):
                stamped.header.stamp.sec, stamped.header.stamp.nanosec = (
                    ints[2 * k],
                    ints[2 * k + 1],
                )
            return message

        self.layout = CdrLayout(
            interfaces.TF_MESSAGE, build, 7 * len(self.joints), 2 * len(self.joints)
        )

    def render(
        self, names: Sequence[str], positions: np.ndarray, stamp_ints: np.ndarray
    ) -> list[bytes]:
        index = {name: i for i, name in enumerate(names)}
        missing = [j.name for j in self.joints if j.name not in index]
        if missing:
            raise MessageError(
                f"joint state names {list(names)} do not cover {self.tree.robot_name}'s moving "
                f"joints {[j.name for j in self.joints]}: missing {missing}"
            )
        m = positions.shape[0]
        floats = np.empty((m, 7 * len(self.joints)))
        for k, (joint, rest) in enumerate(zip(self.joints, self.rest, strict=True)):
            value = positions[:, index[joint.name]]
            origin_xyzw = np.array(quaternion_xyzw(joint.origin[:3, :3]))
            if joint.type == "prismatic":
                direction = joint.origin[:3, :3] @ (joint.axis / np.linalg.norm(joint.axis))
                floats[:, 7 * k : 7 * k + 3] = joint.origin[:3, 3] + value[:, None] * direction
                floats[:, 7 * k + 3 : 7 * k + 7] = origin_xyzw
            else:
                floats[:, 7 * k : 7 * k + 3] = rest.translation
                floats[:, 7 * k + 3 : 7 * k + 7] = moving_quaternions(
                    origin_xyzw, joint.axis, value
                )
        return self.layout.render(floats, np.tile(stamp_ints, (1, len(self.joints))))


def _records(
    path: Path, on_progress: Callable[[int], None] | None = None
) -> Iterator[tuple[Channel, Message]]:
    """The recording's messages in file order, which is the recorder's write order.

    Streamed (no index, no log-time sort: the writer thread wrote them in order), so a
    cut-off recording exports as far as it reads.
    """
    channels: dict[int, Channel] = {}
    with path.open("rb") as stream:
        try:
            for count, record in enumerate(StreamReader(stream, skip_magic=False).records):
                if on_progress is not None and count % _PROGRESS_EVERY == 0:
                    on_progress(stream.tell())
                if isinstance(record, Channel):
                    channels[record.id] = record
                elif isinstance(record, Message) and record.channel_id in channels:
                    yield channels[record.channel_id], record
        except (McapError, EOFError, ValueError) as exc:
            log.warning("%s ends early (%s); exported what was readable", path, exc)


def export_rosbag2(
    recording: str | Path,
    output: str | Path,
    robot: str = keys.DEFAULT_ROBOT,
    *,
    on_progress: Callable[[int, ExportStats], None] | None = None,
) -> ExportStats:
    """Write ``output`` (a new directory) as a rosbag2 of ``robot``'s topics in ``recording``.

    ``on_progress(bytes_read, stats)`` is called every few thousand records (a long
    recording takes a minute). An exception on the way, a Ctrl-C included, leaves no
    ``output``: it was new, so removing it loses nothing, and a half bag would pass for whole.
    """
    output = Path(output)
    if not Path(recording).is_file():
        raise ExportError(f"recording {str(recording)!r} does not exist")
    if output.exists():
        raise ExportError(f"output {str(output)!r} exists already; rosbag2 wants a new directory")
    handlers: dict[str, Callable[[_Bag, bytes, int], None]] = {
        keys.bus_joint_states(robot): _Bag.joint_states,
        keys.model_urdf(robot): _Bag.urdf,
        keys.bus_status(robot): _Bag.status,
        keys.bus_trajectory(robot): _Bag.trajectory,
    }
    stats = ExportStats()
    try:
        writer = Writer(output, version=9, storage_plugin=StoragePlugin.MCAP)
        writer.open()
    except (WriterError, OSError) as exc:
        raise ExportError(f"cannot write {str(output)!r}: {exc}") from None
    done = False
    try:
        bag = _Bag(writer, stats)
        progress = None if on_progress is None else (lambda read: on_progress(read, stats))
        for channel, message in _records(Path(recording), progress):
            handler = handlers.get(channel.topic)
            if handler is None or channel.metadata.get("zenoh_kind", "put") != "put":
                continue
            try:
                handler(bag, message.data, message.log_time)
            except (MessageError, ValueError, KeyError, TypeError, UnicodeDecodeError) as exc:
                stats.skipped += 1
                log.warning(
                    "skipped a sample on %s at %d: %s", channel.topic, message.log_time, exc
                )
        bag.flush()
        done = True
    finally:
        writer.close()
        if not done:
            shutil.rmtree(output, ignore_errors=True)
    return stats
