"""What the recorder's files promise: recovering never destroys (issue 20 item 6), and every
JSON message, deletes included, is valid JSON of its channel's schema (issue 25 item 4)."""

from __future__ import annotations

import json
import os
import threading
from pathlib import Path

import jsonschema
import pytest
import zenoh
from mcap.reader import make_reader
from mcap.writer import Writer

from common.fabric import keys
from common.fabric.messages import ModelInfo, Sequence
from common.fabric.validation import schema_bytes
from services.recorder.mcap_log import KIND_DELETE, McapLog
from services.recorder.record import Recorder, RecorderOptions
from services.recorder.recover import RecoverError, recover
from services.recorder.replay import replay
from tests.conftest import run_moirs, wait_for

SEQUENCE = Sequence(sequence="H1-L1", model_id="m-1", modules=())
INFO = ModelInfo(model_id="m-1", dof=2, joint_names=("joint_1", "joint_2"))


def _cut_off_recording(path: Path, messages: int = 20) -> bytes:
    """A recording killed mid-way (no summary, no footer), as a SIGKILL leaves it."""
    log = McapLog(str(path))
    channel = log.register_channel("moirs/arm/test/counter", "text/plain")
    for i in range(messages):
        log.write(channel, str(i).encode(), i, i)
    log.flush()
    data = path.read_bytes()
    log.close()
    data = data[: len(data) - 7]  # no footer: what the kill left
    path.write_bytes(data)
    return data


def _count(path: Path) -> int:
    with path.open("rb") as f:
        return sum(1 for _ in make_reader(f).iter_messages())


# -- recover never destroys -------------------------------------------------------------------
def test_recover_refuses_an_existing_output_and_replaces_it_only_with_force(
    tmp_path: Path,
) -> None:
    source, target = tmp_path / "in.mcap", tmp_path / "out.mcap"
    original = _cut_off_recording(source)
    target.write_bytes(b"precious")
    with pytest.raises(RecoverError, match=r"out\.mcap' exists: expected a new file \(--force"):
        recover(source, target)
    assert target.read_bytes() == b"precious"
    stats = recover(source, target, force=True)
    assert stats.messages == 20 == _count(target)
    assert source.read_bytes() == original
    assert sorted(p.name for p in tmp_path.iterdir()) == ["in.mcap", "out.mcap"], "no temp left"


@pytest.mark.parametrize("link", ["hard", "symbolic"])
def test_recover_never_writes_over_its_input_even_with_force(tmp_path: Path, link: str) -> None:
    source, target = tmp_path / "in.mcap", tmp_path / "alias.mcap"
    original = _cut_off_recording(source)
    (os.link if link == "hard" else os.symlink)(source, target)
    for force in (False, True):
        with pytest.raises(RecoverError, match=r"is the input .* itself"):
            recover(source, target, force=force)
    assert source.read_bytes() == original


def test_a_failed_recover_leaves_the_output_as_it_was(tmp_path: Path) -> None:
    garbage, target = tmp_path / "garbage.mcap", tmp_path / "out.mcap"
    garbage.write_bytes(b"this is not an MCAP file at all")
    with pytest.raises(RecoverError, match="is not an MCAP recording"):
        recover(garbage, target)
    assert not target.exists()
    target.write_bytes(b"precious")
    with pytest.raises(RecoverError, match="is not an MCAP recording"):
        recover(garbage, target, force=True)
    assert target.read_bytes() == b"precious"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["garbage.mcap", "out.mcap"]


def test_recover_cli_exits_nonzero_naming_the_output_and_keeps_it(tmp_path: Path) -> None:
    source, target = tmp_path / "in.mcap", tmp_path / "out.mcap"
    _cut_off_recording(source)
    target.write_bytes(b"precious")
    proc = run_moirs("record", "--recover", str(source), str(target))
    assert proc.returncode != 0 and "exists" in proc.stderr and str(target) in proc.stderr
    assert target.read_bytes() == b"precious"
    proc = run_moirs("record", "--recover", str(source), str(target), "--force")
    assert proc.returncode == 0, proc.stderr
    assert "recovered 20 messages" in proc.stdout and _count(target) == 20


# -- deletes are valid JSON ------------------------------------------------------------------------
def _record_puts_and_deletes(session: zenoh.Session, other: zenoh.Session, path: Path) -> None:
    recorder = Recorder(session, RecorderOptions(output=str(path), key_expr=keys.robot_all()))
    with recorder:
        probe = other.declare_publisher(keys.discovery_sequence())
        wait_for(lambda: probe.matching_status.matching, what="the recorder's subscriber")
        for key, message in (
            (keys.discovery_sequence(), SEQUENCE),
            (keys.model_info(), INFO),
        ):
            other.put(key, message.to_json(), encoding="application/json")
            other.delete(key)
        wait_for(lambda: recorder.message_count >= 4, what="2 puts and 2 deletes")
        probe.undeclare()


def test_every_json_message_validates_against_its_channel_schema(
    zenoh_session, tmp_path: Path
) -> None:
    path = tmp_path / "deletes.mcap"
    _record_puts_and_deletes(zenoh_session(), zenoh_session(), path)
    seen: dict[tuple[str, str], int] = {}
    with path.open("rb") as f:
        for schema, channel, message in make_reader(f).iter_messages():
            if channel.message_encoding != "json":
                continue
            body = json.loads(message.data)  # a 0-byte message fails here
            assert schema is not None and schema.encoding == "jsonschema", channel.topic
            jsonschema.validate(body, json.loads(schema.data))
            ident = (channel.topic, channel.metadata["zenoh_kind"])
            seen[ident] = seen.get(ident, 0) + 1
    for key in (keys.discovery_sequence(), keys.model_info()):
        assert seen[(key, "put")] == 1 and seen[(key, KIND_DELETE)] == 1, seen


def _old_style_delete_recording(path: Path) -> None:
    """A recording as the recorder wrote it before: a 0-byte delete on the key's JSON channel."""
    with path.open("wb") as f:
        writer = Writer(f)
        writer.start(profile="moirs", library="moirs-recorder")
        schema = writer.register_schema("moirs.Sequence", "jsonschema", schema_bytes("sequence"))
        meta = {"zenoh_encoding": "application/json", "zenoh_kind": "put"}
        put = writer.register_channel(keys.discovery_sequence(), "json", schema, meta)
        gone = writer.register_channel(
            keys.discovery_sequence(),
            "json",
            schema,
            {"zenoh_encoding": "zenoh/bytes", "zenoh_kind": "delete"},
        )
        writer.add_message(put, 1_000, SEQUENCE.to_json(), 1_000)
        writer.add_message(gone, 2_000, b"", 2_000)
        writer.finish()


@pytest.mark.parametrize("style", ["old", "new"])
def test_replay_puts_deletes_back_as_deletes(zenoh_session, tmp_path: Path, style: str) -> None:
    path = tmp_path / f"{style}.mcap"
    if style == "old":
        _old_style_delete_recording(path)
    else:
        _record_puts_and_deletes(zenoh_session(), zenoh_session(), path)
    listener = zenoh_session()
    got: list[zenoh.SampleKind] = []
    done = threading.Event()

    def on_sample(sample: zenoh.Sample) -> None:
        got.append(sample.kind)
        if sample.kind == zenoh.SampleKind.DELETE:
            done.set()

    sub = listener.declare_subscriber(keys.discovery_sequence(), on_sample)
    replayer = zenoh_session()
    probe = replayer.declare_publisher(keys.discovery_sequence())
    wait_for(lambda: probe.matching_status.matching, what="the listener")
    replay(replayer, path, rate=0, as_robot=None, commands=True)
    assert done.wait(5), got
    sub.undeclare()
    assert got == [zenoh.SampleKind.PUT, zenoh.SampleKind.DELETE]
