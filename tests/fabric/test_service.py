"""The service fabric on a real router: bad payloads never kill a service; clean stops."""

from __future__ import annotations

import signal
import subprocess
import threading
import time
from pathlib import Path

import pytest
import zenoh
from mcap.reader import SeekingReader

from common.fabric import keys
from common.fabric.exceptions import MessageError
from common.fabric.messages import (
    ErrorReply,
    ModelInfo,
    PlanRequest,
    Status,
    Trajectory,
    Unplug,
)
from common.fabric.service import ReplyError, Service, put, request, wait_subscribed
from tests.conftest import MOIRS, run_moirs, wait_for

INFO = ModelInfo(model_id="m1", dof=1, joint_names=("j1",))


def test_bad_payload_is_rejected_and_the_service_goes_on(zenoh_session) -> None:
    got: list[Status] = []
    with Service(zenoh_session(), "arm", "testsvc", handle_signals=False) as svc:
        svc.subscribe(keys.bus_status(), lambda msg, _sample: got.append(msg), Status)

        def explode(_sample: zenoh.Sample) -> None:
            raise RuntimeError("callback bug")

        svc.subscribe(keys.bus_stop(), explode)
        client = zenoh_session()
        pub = client.declare_publisher(keys.bus_status())
        wait_for(lambda: pub.matching_status.matching, what="the subscriber")
        pub.put(b'{"state": "dancing", "reason": "", "model_id": ""}')
        pub.put(b"\xff not json")
        client.put(keys.bus_stop(), b"{}")
        put(client, keys.bus_status(), Status(state="idle", model_id="m1"))
        wait_for(lambda: got and svc.rejected >= 3, what="the good status after bad ones")
        assert got == [Status(state="idle", model_id="m1")]
        assert svc.rejected == 3


def test_queryable_answers_error_replies_and_goes_on(zenoh_session) -> None:
    with Service(zenoh_session(), "arm", "planner", handle_signals=False) as svc:

        def plan(req: PlanRequest, _query: zenoh.Query) -> Trajectory:
            if req.goal.position is not None:
                raise MessageError("positions are not supported here")
            return Trajectory("m1", ("j1",), ())  # breaks the schema: no points

        svc.serve(keys.planner_plan(), plan, PlanRequest)
        client = zenoh_session()
        with pytest.raises(ReplyError) as info:
            request(client, keys.planner_plan(), Trajectory, (b'{"goal": 3}', "application/json"))
        assert info.value.kind == "bad_request" and "/goal" in info.value.message
        with pytest.raises(ReplyError) as info:
            request(
                client,
                keys.planner_plan(),
                Trajectory,
                PlanRequest.from_dict({"goal": {"position": [0, 0, 0]}}),
            )
        assert (info.value.kind, info.value.message) == (
            "bad_request",
            "positions are not supported here",
        )
        with pytest.raises(ReplyError) as info:  # the handler's reply breaks the schema
            request(
                client,
                keys.planner_plan(),
                Trajectory,
                PlanRequest.from_dict({"goal": {"joints": [0]}}),
            )
        assert info.value.kind == "internal" and "/points" in info.value.message
        assert svc.rejected == 3
        with pytest.raises(ReplyError) as info:
            request(client, keys.scene(), Trajectory, timeout_s=0.3)
        assert info.value.kind == "timeout"


def test_latest_values_answer_one_snapshot(zenoh_session) -> None:
    with Service(zenoh_session(), "arm", "modelgen", handle_signals=False) as svc:
        latest = svc.latest("moirs/arm/model/*")
        client = zenoh_session()
        with pytest.raises(ReplyError) as info:
            request(client, keys.model_info(), ModelInfo)
        assert info.value.kind == "no_model"
        puts: list[str] = []
        client.declare_subscriber("moirs/arm/model/*", lambda s: puts.append(str(s.key_expr)))
        # A new subscription takes a moment to reach the router; until a probe put arrives,
        # a put could pass it by.
        probe = "moirs/arm/model/probe"
        wait_for(lambda: svc.session.put(probe, b"") or probe in puts, what="the subscription")
        puts.clear()
        urdf = (f"<robot name='{INFO.model_id}'/>", "application/xml")
        assert latest.publish({keys.model_urdf(): urdf, keys.model_info(): INFO}) == [
            keys.model_urdf(),
            keys.model_info(),
        ]
        assert latest.publish({keys.model_urdf(): urdf}) == [], "unchanged: no put"
        assert request(client, keys.model_info(), ModelInfo) == INFO
        replies = {
            str(r.ok.key_expr): r.ok.payload.to_bytes()
            for r in client.get("moirs/arm/model/*")
            if r.ok is not None
        }
        assert replies == {keys.model_urdf(): urdf[0].encode(), keys.model_info(): INFO.to_json()}
        # Probe puts still in flight may land after the clear: count only the model keys.
        wait_for(lambda: len([k for k in puts if k != probe]) >= 2, what="the two puts")
        assert [k for k in puts if k != probe] == [keys.model_urdf(), keys.model_info()]
        with pytest.raises(ValueError, match="outside"):
            latest.publish({keys.scene(): INFO})


def test_liveliness_token_and_stop(zenoh_session) -> None:
    watcher = zenoh_session()
    changes: list[tuple[str, zenoh.SampleKind]] = []
    watcher.liveliness().declare_subscriber(
        keys.alive_all(), lambda s: changes.append((str(s.key_expr), s.kind)), history=True
    )
    svc = Service(zenoh_session(), "arm", "discovery", handle_signals=False)
    with svc:
        wait_for(lambda: changes, what="the token")
        threading.Timer(0.1, svc.stop).start()
        assert svc.wait(5.0) is True
    wait_for(lambda: len(changes) == 2, what="the token's end")
    assert changes == [
        (keys.alive("arm", "discovery"), zenoh.SampleKind.PUT),
        (keys.alive("arm", "discovery"), zenoh.SampleKind.DELETE),
    ]
    assert Service(zenoh_session(), "arm", "x", handle_signals=False).wait(0.05) is False


def test_sigterm_stops_the_recorder_cleanly(zenoh_router, subprocess_env, tmp_path: Path) -> None:
    out = tmp_path / "clean.mcap"
    session = zenoh.open(zenoh_router.client_config())
    seen: list[zenoh.SampleKind] = []
    session.liveliness().declare_subscriber(
        keys.alive("arm", "recorder"), lambda s: seen.append(s.kind)
    )
    proc = subprocess.Popen(
        [
            *MOIRS,
            "record",
            "-o",
            str(out),
            "--connect",
            zenoh_router.endpoint,
            "--log-level",
            "warning",
        ],
        env=subprocess_env,
    )
    try:
        # a bound for a start-up on a busy machine, not a sleep
        wait_for(lambda: seen, timeout_s=90, what="the recorder's token")
        put(session, keys.bus_status(), Status(state="idle"))
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=60) == 0
        wait_for(lambda: zenoh.SampleKind.DELETE in seen, what="the token's end")
    finally:
        if proc.poll() is None:
            proc.kill()
        session.close()
    with out.open("rb") as f:
        summary = SeekingReader(f).get_summary()
    assert summary is not None and summary.statistics is not None
    assert summary.statistics.message_count >= 1


def test_cli_errors_are_one_line_with_status_2(subprocess_env, tmp_path: Path) -> None:
    missing = tmp_path / "missing.mcap"
    result = run_moirs("replay", str(missing), env=subprocess_env, timeout_s=30)
    assert result.returncode == 2
    assert result.stderr.strip().count("\n") == 0 and str(missing) in result.stderr
    result = run_moirs("replay", "x", "--rate", "-1", env=subprocess_env, timeout_s=30)
    assert result.returncode == 2 and "'-1'" in result.stderr


def test_error_reply_shape() -> None:
    assert ErrorReply("timeout", "t").to_dict() == {"error": {"kind": "timeout", "message": "t"}}


def test_rejection_logs_are_rate_limited_per_key_with_a_count(caplog) -> None:
    import logging

    from common.fabric.rejections import RejectionLog

    log = RejectionLog(logging.getLogger("moirs.test.rejections"), interval_s=0.2)
    with caplog.at_level(logging.WARNING, logger="moirs.test.rejections"):
        written = [log.report("key/a", logging.WARNING, f"bad {i}") for i in range(1000)]
        assert written.count(True) == 1  # the first line, at once
        assert log.report("key/b", logging.WARNING, "x" * 100_000)  # another key: its own line
        time.sleep(0.25)
        assert log.report("key/a", logging.WARNING, "bad again")
        log.report("key/a", logging.WARNING, "bad once more")
        log.flush()
    lines = [r.getMessage() for r in caplog.records]
    assert lines[0] == "bad 0"
    assert len(lines[1]) < 400 and "100000 characters in all" in lines[1]
    assert lines[2].startswith("bad again (and 999 more rejected on this key in the last 0.")
    assert lines[3] == "key/a: 1 more rejected since the last line"
    assert len(lines) == 4


def test_a_service_counts_every_rejection_and_logs_a_few(zenoh_session, caplog) -> None:
    import logging

    session, client = zenoh_session(), zenoh_session()
    got: list[Unplug] = []
    with Service(session, "ratetest", "sim", handle_signals=False) as svc:
        svc.subscribe(keys.sim_unplug("ratetest"), lambda m, _s: got.append(m), Unplug)
        # a put needs a subscriber: wait until the router has the subscription, not a while
        assert wait_subscribed(client, keys.sim_unplug("ratetest"), timeout_s=30)
        with caplog.at_level(logging.WARNING, logger="moirs.sim"):
            for i in range(500):
                client.put(
                    keys.sim_unplug("ratetest"),
                    b"x" * 2000 if i % 2 else b"nope",
                    congestion_control=zenoh.CongestionControl.BLOCK,
                )
            client.put(keys.sim_unplug("ratetest"), b'{"position": 2}')
            wait_for(lambda: bool(got), what="the good one after 500 bad ones")
    assert svc.rejected == 500
    assert got[0].position == 2 and svc.failed == 0
    lines = [r.getMessage() for r in caplog.records if r.name == "moirs.sim"]
    assert 1 <= len(lines) <= 10, lines
    assert all(len(line) < 500 for line in lines)
