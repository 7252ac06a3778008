"""The shared status and acknowledgement API: status keys, Ack replies, reliable command puts.

Real Zenoh sessions on the test router; waits are on replies and samples, never on sleeps.
"""

from __future__ import annotations

import queue
from collections.abc import Callable

import pytest
import zenoh

from common.fabric import keys
from common.fabric.exceptions import MoirsError
from common.fabric.lifecycle import StatusReporter
from common.fabric.messages import Ack, Plug, ServiceStatus
from common.fabric.service import (
    NoAnswerError,
    ReplyError,
    Service,
    command,
    put,
    request,
    wait_answering,
)


def _statuses(session: zenoh.Session, robot: str) -> queue.Queue[ServiceStatus]:
    got: queue.Queue[ServiceStatus] = queue.Queue()
    session.declare_subscriber(
        keys.service_status_all(robot),
        lambda sample: got.put(ServiceStatus.from_json(sample.payload.to_bytes())),
    )
    return got


def test_status_reporter_puts_on_change_and_answers_queries(
    zenoh_session: Callable[[], zenoh.Session],
) -> None:
    # The watcher shares the server's session, so its subscription is in place before the first
    # put (across sessions it would race the router); the query goes through the router.
    server, client = zenoh_session(), zenoh_session()
    got = _statuses(server, "life1")
    with Service(server, "life1", "planner", handle_signals=False) as svc:
        status = StatusReporter(svc)
        status.report("loading", "mod3-abc", "building the roadmap")
        status.report("loading", "mod3-abc", "building the roadmap")  # no change: no put
        status.report("ready", "mod3-abc")
        seen = [got.get(timeout=5.0) for _ in range(3)]
        assert [(s.state, s.model_id) for s in seen] == [
            ("waiting", None),
            ("loading", "mod3-abc"),
            ("ready", "mod3-abc"),
        ]
        assert seen[1].reason == "building the roadmap"
        assert seen[2].since_ns >= seen[1].since_ns
        assert got.empty()
        latest = request(client, keys.service_status("life1", "planner"), ServiceStatus)
        assert (latest.service, latest.state, latest.model_id) == ("planner", "ready", "mod3-abc")
        with pytest.raises(ValueError, match="'busy' is not one of waiting, loading"):
            status.report("busy", "mod3-abc")


def test_command_answers_a_query_and_runs_a_put(
    zenoh_session: Callable[[], zenoh.Session],
) -> None:
    client, server = zenoh_session(), zenoh_session()
    plugged: queue.Queue[str] = queue.Queue()

    def on_plug(msg: Plug) -> Ack:
        if msg.unit.startswith("H") and not plugged.empty():
            raise MoirsError(f"unit {msg.unit!r}: an H module cannot follow an L module")
        plugged.put(msg.unit)
        return Ack("accepted", details={"position": plugged.qsize()})

    key = keys.sim_plug("life2")
    with Service(server, "life2", "sim", handle_signals=False) as svc:
        svc.command(key, on_plug, Plug)
        # a client that has just seen the service comes up waits for its queryable first
        assert wait_answering(client, key)
        ack = command(client, key, Plug("L1"))
        assert ack.accepted and ack.details == {"position": 1}
        refused = command(client, key, Plug("H1"))
        assert not refused.accepted
        assert "'H1'" in refused.reason
        put(client, key, Plug("L4"))  # the put form runs the same handler
        assert [plugged.get(timeout=5.0) for _ in range(2)] == ["L1", "L4"]
        with pytest.raises(ReplyError) as bad:
            request(client, key, Ack, (b'{"unit": 3}', "application/json"))
        assert bad.value.kind == "bad_request"
    with pytest.raises(NoAnswerError, match=r"within 0\.5 s"):
        command(client, key, Plug("L1"), timeout_s=0.5)
