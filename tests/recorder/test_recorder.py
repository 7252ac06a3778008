"""Recorder and replay over a real Zenoh router: round trip, crash recovery, liveliness."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import threading
import time
from collections import defaultdict
from pathlib import Path

import pytest
import zenoh
from mcap.reader import SeekingReader, make_reader

from common.fabric import keys
from common.fabric.messages import JointState, LivelinessChange, Sequence
from services.recorder.files import is_complete, run_files
from services.recorder.record import Recorder, RecorderOptions
from services.recorder.recover import recover
from services.recorder.replay import iter_recording, replay
from tests.conftest import MOIRS, wait_for

URDF = "<robot name='r'><link name='base_link'/></robot>"
SEQUENCE = Sequence(sequence="H1-L1", model_id="m-1", modules=())


def read_channels(path: Path) -> dict[str, list[tuple[str, str, bytes]]]:
    """topic -> [(kind, zenoh encoding, data)], in log-time order, from an indexed file."""
    out: dict[str, list[tuple[str, str, bytes]]] = defaultdict(list)
    with path.open("rb") as f:
        for _schema, channel, message in make_reader(f).iter_messages():
            meta = channel.metadata
            out[channel.topic].append((meta["zenoh_kind"], meta["zenoh_encoding"], message.data))
    return dict(out)


def wait_matching(publisher: zenoh.Publisher) -> None:
    wait_for(lambda: publisher.matching_status.matching, what="the recorder's subscriber")


def publish_sample_traffic(session: zenoh.Session) -> int:
    """Put one of each kind of traffic; return how many samples the recorder should keep."""
    status = session.declare_publisher(keys.bus_status(), encoding=zenoh.Encoding.APPLICATION_JSON)
    wait_matching(status)
    token = session.liveliness().declare_token(keys.alive("arm", "testsvc"))
    session.put(keys.discovery_sequence(), SEQUENCE.to_json(), encoding="application/json")
    session.put(keys.model_urdf(), URDF, encoding="application/xml")
    session.put(keys.can(), b"\x01\x02\x03", encoding="zenoh/bytes")  # excluded by default
    session.put("moirs/arm/custom/raw", b"\x00\xff", encoding="application/octet-stream")
    for i in range(50):
        state = JointState(i, ("j1",), (0.01 * i,), (0.0,), (0.0,))
        session.put(
            keys.bus_joint_states(),
            state.to_json(),
            encoding="application/json",
            congestion_control=zenoh.CongestionControl.BLOCK,
        )
    status.put(b'{"state":"idle","reason":"","model_id":"m-1"}')
    session.delete("moirs/arm/custom/raw")
    token.undeclare()
    status.undeclare()
    return 1 + 1 + 1 + 50 + 1 + 1 + 2  # sequence, urdf, raw, states, status, delete, token x2


def record_while(session: zenoh.Session, path: Path, action) -> Recorder:  # type: ignore[no-untyped-def]
    recorder = Recorder(session, RecorderOptions(output=str(path), key_expr=keys.robot_all()))
    with recorder:
        expected = action()
        wait_for(lambda: recorder.message_count >= expected, what=f"{expected} messages")
        time.sleep(0.1)  # anything extra (a duplicate, the CAN frame) would arrive by now
    return recorder


def test_record_writes_channels_schemas_and_liveliness(zenoh_session, tmp_path: Path) -> None:
    recorder_session, publisher_session = zenoh_session(), zenoh_session()
    path = tmp_path / "a.mcap"
    record_while(recorder_session, path, lambda: publish_sample_traffic(publisher_session))

    with path.open("rb") as f:
        reader = SeekingReader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        channels = {c.topic + "|" + c.metadata["zenoh_kind"]: c for c in summary.channels.values()}
        schemas = summary.schemas
    assert keys.can() + "|put" not in channels, "the CAN channel is excluded by default"
    seq = channels[keys.discovery_sequence() + "|put"]
    assert seq.message_encoding == "json"
    assert schemas[seq.schema_id].encoding == "jsonschema"
    assert schemas[seq.schema_id].name == "moirs.Sequence"
    assert json.loads(schemas[seq.schema_id].data)["$id"].startswith("urn:moirs:schema:sequence")
    urdf = channels[keys.model_urdf() + "|put"]
    assert (urdf.message_encoding, urdf.schema_id) == ("application/xml", 0)
    assert channels["moirs/arm/custom/raw|put"].message_encoding == "application/octet-stream"
    assert "moirs/arm/custom/raw|delete" in channels

    topics = read_channels(path)
    assert [
        LivelinessChange.from_json(d).alive for _k, _e, d in topics[keys.alive("arm", "testsvc")]
    ] == [True, False]
    states = [JointState.from_json(d).stamp_ns for _k, _e, d in topics[keys.bus_joint_states()]]
    assert states == list(range(50)), "every joint state, in order"
    assert topics[keys.model_urdf()] == [("put", "application/xml", URDF.encode())]


def test_record_replay_round_trip_message_for_message(zenoh_session, tmp_path: Path) -> None:
    first, second = tmp_path / "first.mcap", tmp_path / "second.mcap"
    record_while(zenoh_session(), first, lambda: publish_sample_traffic(zenoh_session()))
    original = read_channels(first)
    expected = sum(len(v) for v in original.values())

    replayer = zenoh_session()

    def replay_all() -> int:
        probe = replayer.declare_publisher(keys.bus_status())
        wait_matching(probe)
        probe.undeclare()
        stats = replay(replayer, first, rate=0, as_robot=None, commands=True)
        assert stats.messages == expected
        return expected

    record_while(zenoh_session(), second, replay_all)
    assert read_channels(second) == original


def test_replay_keeps_timing_and_filters_topics(zenoh_session, tmp_path: Path) -> None:
    path = tmp_path / "timed.mcap"

    def paced() -> int:
        session = zenoh_session()
        pub = session.declare_publisher(keys.bus_status())
        wait_matching(pub)
        for i in range(5):
            pub.put(json.dumps({"state": "idle", "reason": str(i), "model_id": ""}))
            session.put(keys.scene(), b'{"obstacles":[]}', encoding="application/json")
            time.sleep(0.1)
        return 10

    record_while(zenoh_session(), path, paced)
    listener = zenoh_session()
    got: list[tuple[float, str]] = []
    sub = listener.declare_subscriber(
        keys.robot_all(), lambda s: got.append((time.monotonic(), str(s.key_expr)))
    )
    replayer = zenoh_session()
    probe = replayer.declare_publisher(keys.bus_status())
    wait_matching(probe)
    stats = replay(replayer, path, rate=2.0, topics=["moirs/arm/bus/*"], as_robot=None)
    wait_for(lambda: len(got) >= 5, what="5 replayed status messages")
    sub.undeclare()
    assert stats.messages == 5
    assert {key for _t, key in got} == {keys.bus_status()}, "--topics keeps only bus/*"
    span_s = got[-1][0] - got[0][0]
    # recorded 0.4 s apart, at rate 2: 0.2 s (allow scheduling slack, but not "as fast as can")
    assert 0.15 <= span_s <= 0.4, span_s


def test_sigkill_loses_at_most_one_second_and_recovers(
    zenoh_router, zenoh_session, subprocess_env, tmp_path: Path
) -> None:
    raw, fixed = tmp_path / "killed.mcap", tmp_path / "recovered.mcap"
    session = zenoh_session()
    alive = keys.alive("arm", "recorder")
    seen: list[str] = []
    watch = session.liveliness().declare_subscriber(alive, lambda s: seen.append(str(s.kind)))
    proc = subprocess.Popen(
        [
            *MOIRS,
            "record",
            "-o",
            str(raw),
            "--flush-interval",
            "0.5",
            "--connect",
            zenoh_router.endpoint,
            "--log-level",
            "warning",
        ],
        env=subprocess_env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    try:
        wait_for(lambda: bool(seen), timeout_s=15, what="the recorder's liveliness token")
        pub = session.declare_publisher(
            keys.bus_joint_states(), congestion_control=zenoh.CongestionControl.BLOCK
        )
        wait_matching(pub)
        sent_at: list[float] = []
        start = time.monotonic()
        while time.monotonic() - start < 2.2:  # ~1 kHz for 2.2 s
            sent_at.append(time.monotonic())
            pub.put(str(len(sent_at) - 1).encode())
            time.sleep(0.001)
        kill_time = time.monotonic()
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=5)
    finally:
        if proc.poll() is None:
            proc.kill()
        watch.undeclare()

    with raw.open("rb") as f, pytest.raises(Exception):  # noqa: B017 - no summary: unreadable
        SeekingReader(f).get_summary()
    stats = recover(raw, fixed)
    assert stats.truncated is not None
    with fixed.open("rb") as f:
        reader = SeekingReader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        survived = {
            int(m.data) for _s, _c, m in reader.iter_messages(topics=[keys.bus_joint_states()])
        }
    assert summary.statistics.message_count == stats.messages >= len(survived) > 0
    missing = [i for i in range(len(sent_at)) if i not in survived]
    first_lost_s = kill_time - sent_at[missing[0]] if missing else 0.0
    print(f"sent {len(sent_at)}, survived {len(survived)}, loss window {first_lost_s:.3f} s")
    assert survived == set(range(len(survived))), "what survived is a gap-free prefix"
    assert first_lost_s <= 1.0, f"lost messages sent {first_lost_s:.3f} s before the kill"


# -- issue 14: a recording is never overwritten ---------------------------------------------

#: docs/architecture.md: a SIGKILL loses at most the flush interval (0.5 s) plus what sat in
#: the FIFO; the bound we promise and test is 1 s
FLUSH_WINDOW_S = 1.0


def test_an_existing_file_is_never_overwritten(zenoh_session, tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    path.write_bytes(b"precious")
    outputs = []
    for _ in range(3):
        recorder = Recorder(zenoh_session(), RecorderOptions(output=str(path)))
        with recorder:
            outputs.append(recorder.output)
    assert outputs == [tmp_path / "run.1.mcap", tmp_path / "run.2.mcap", tmp_path / "run.3.mcap"]
    assert path.read_bytes() == b"precious"
    assert run_files(path) == [path, *outputs]
    assert all(is_complete(p) for p in outputs) and not is_complete(path)


def _recorder_pids(up_pid: int) -> list[int]:
    """Children of ``moirs up`` running ``moirs record`` (Linux /proc)."""
    pids = []
    for child in Path(f"/proc/{up_pid}/task/{up_pid}/children").read_text().split():
        cmdline = Path(f"/proc/{child}/cmdline").read_bytes().split(b"\0")
        if b"record" in cmdline:
            pids.append(int(child))
    return pids


@pytest.mark.slow
def test_sigkill_of_the_recorder_under_moirs_up_three_times(tmp_path: Path) -> None:
    from moirs.harness import UpProcess

    record = tmp_path / "run.mcap"
    up = UpProcess(tmp_path, only=("sim",), record=record, capture=True)
    token_events: list[tuple[float, bool]] = []
    sent: list[float] = []  # sent[i]: when counter i went out
    stop = threading.Event()
    try:
        up.session.liveliness().declare_subscriber(
            keys.alive("arm", "recorder"),
            lambda s: token_events.append((time.monotonic(), s.kind == zenoh.SampleKind.PUT)),
            history=True,
        )

        def publish() -> None:
            pub = up.session.declare_publisher(
                "moirs/arm/test/counter", congestion_control=zenoh.CongestionControl.BLOCK
            )
            while not stop.is_set():
                sent.append(time.monotonic())
                pub.put(str(len(sent) - 1).encode())
                time.sleep(0.002)

        publisher = threading.Thread(target=publish, daemon=True)
        publisher.start()
        lives: list[tuple[float, float]] = []  # (token up, kill) per killed recorder
        for kill in range(3):
            ups = 2 * kill + 1
            wait_for(lambda: len(token_events) == ups, 30, f"recorder {kill + 1} up")  # noqa: B023
            time.sleep(2.0)
            (pid,) = _recorder_pids(up.process.pid)
            kill_s = time.monotonic()
            os.kill(pid, signal.SIGKILL)
            lives.append((token_events[-1][0], kill_s))
            wait_for(lambda: len(token_events) == ups + 1, 10, f"recorder {kill + 1} gone")  # noqa: B023
        wait_for(lambda: len(token_events) == 7, 30, "the fourth recorder up")
        time.sleep(1.0)
        stop.set()
        publisher.join(5)
    finally:
        stop.set()
        status, output = up.stop()
    assert status == 130, output  # a clean stop after Ctrl-C

    files = run_files(record)
    assert files == [record] + [tmp_path / f"run.{i}.mcap" for i in (1, 2, 3)], output
    for path in files:
        assert str(path) in output, f"moirs up did not print {path}:\n{output}"
    assert [is_complete(p) for p in files] == [False, False, False, True]
    # what docker-compose shows: each restarted recorder logs the parts before it
    record_log = (tmp_path / "record.log").read_text()
    assert f"earlier part of this recording: {files[2]} (cut off" in record_log
    survived: set[int] = set()
    for index, path in enumerate(files):
        if index < 3:
            stats = recover(path, tmp_path / f"recovered-{index}.mcap")
            assert stats.truncated is not None and stats.messages > 0, path
        counters = {
            int(m.data) for c, m in iter_recording(path) if c.topic == "moirs/arm/test/counter"
        }
        assert counters, f"{path} reads back empty"
        survived |= counters

    for up_s, kill_s in lives:
        # everything sent while this recorder ran, but for the flush window before the kill
        expected = [i for i, t in enumerate(sent) if up_s + 0.3 <= t <= kill_s - FLUSH_WINDOW_S]
        assert len(expected) > 50, "the test sent too little to judge"
        lost = [i for i in expected if i not in survived]
        assert not lost, f"{len(lost)} messages lost more than {FLUSH_WINDOW_S} s before a kill"


def test_a_recorder_started_late_still_holds_the_current_state(
    zenoh_session, tmp_path: Path
) -> None:
    """State is put on change only: a recorder (re)started after the put asks for it."""
    from common.fabric.service import LatestValues, Service

    with Service(zenoh_session(), "arm", "modelgen", handle_signals=False) as svc:
        model = LatestValues(svc, keys.model_all())
        model.publish({keys.model_urdf(): (URDF, "application/xml")})
        time.sleep(0.2)  # the put is long gone when the recorder starts
        path = tmp_path / "late.mcap"
        with Recorder(zenoh_session(), RecorderOptions(output=str(path))) as recorder:
            wait_for(lambda: recorder.message_count >= 1, what="the model in the recording")
        topics = read_channels(path)
    assert topics[keys.model_urdf()] == [("put", "application/xml", URDF.encode())]
