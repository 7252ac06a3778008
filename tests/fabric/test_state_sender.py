"""State keys are sent so that no full queue drops them (the 30-minute chaos run of
2026-12-25 lost a new arm's ``model/info`` and ``ready`` to the planner and a client): in
order, with blocking congestion control, from a thread of their own, also when said from
inside a Zenoh callback. Real sessions on the test router."""

from __future__ import annotations

import json
import threading
from collections.abc import Callable

import zenoh

from common.fabric import keys
from common.fabric.lifecycle import StatusReporter
from common.fabric.service import Service
from tests.conftest import wait_for


def _routed(listener: zenoh.Session, own: zenoh.Session) -> None:
    """Wait until ``own``'s puts under ``moirs/sender/`` reach ``listener``'s subscriptions
    (a declaration takes a moment to reach the router: a put before it vanishes)."""
    seen = threading.Event()
    sub = listener.declare_subscriber("moirs/sender/probe", lambda _s: seen.set())
    wait_for(lambda: own.put("moirs/sender/probe", b"") or seen.is_set(), 10, "a routed put")
    sub.undeclare()


def test_statuses_go_out_in_order_with_blocking_congestion_control(
    zenoh_session: Callable[[], zenoh.Session],
) -> None:
    listener, own = zenoh_session(), zenoh_session()
    seen: list[tuple[str, zenoh.CongestionControl, str]] = []
    said: list[str] = []
    lock = threading.Lock()

    def on_sample(sample: zenoh.Sample) -> None:
        with lock:
            seen.append((str(sample.key_expr), sample.congestion_control, str(sample.kind)))
            if "status" in str(sample.key_expr):
                said.append(json.loads(sample.payload.to_bytes())["reason"])

    sub = listener.declare_subscriber("moirs/sender/status/**", on_sample)
    values_sub = listener.declare_subscriber("moirs/sender/values/**", on_sample)
    _routed(listener, own)
    with Service(own, "sender", "probe", handle_signals=False) as svc:
        status = StatusReporter(svc)  # "waiting" from its constructor
        reasons = [f"step {i}" for i in range(50)]

        said_once = threading.Event()

        def say(_sample: zenoh.Sample) -> None:  # as a service does on a bad sample
            if said_once.is_set():
                return
            said_once.set()
            for reason in reasons:
                status.report("fault", None, reason)

        trigger = own.declare_subscriber("moirs/sender/trigger", say)
        # until the trigger's subscription has reached the router, a put of it vanishes
        wait_for(
            lambda: listener.put("moirs/sender/trigger", b"") or said_once.is_set(),
            10,
            "the trigger's callback",
            poll_s=0.05,
        )
        key = keys.service_status("sender", "probe")
        wait_for(lambda: len([s for s in seen if s[0] == key]) >= 51, 10, "51 statuses")
        trigger.undeclare()
        latest = svc.latest("moirs/sender/values/**")
        latest.publish({"moirs/sender/values/a": (b"1", "text/plain")})
        latest.clear()
        wait_for(lambda: sum(1 for s in seen if "values" in s[0]) == 2, 10, "put, then delete")
    sub.undeclare()
    values_sub.undeclare()
    with lock:
        statuses = [s for s in seen if s[0] == key]
        values = [s for s in seen if "values" in s[0]]
    assert all(cc == zenoh.CongestionControl.BLOCK for _, cc, _ in statuses + values)
    assert [kind for *_, kind in values] == ["SampleKind.PUT", "SampleKind.DELETE"]
    assert said == ["no model yet", *reasons]  # every one, in the order said


def test_the_last_status_is_sent_before_the_service_ends(
    zenoh_session: Callable[[], zenoh.Session],
) -> None:
    listener, own = zenoh_session(), zenoh_session()
    got: list[bytes] = []
    key = keys.service_status("sender", "last")
    sub = listener.declare_subscriber(key, lambda s: got.append(s.payload.to_bytes()))
    _routed(listener, own)
    with Service(own, "sender", "last", handle_signals=False) as svc:
        status = StatusReporter(svc)
        status.report("ready", None, "the last word")
    # the service has exited: what it said last was sent before (StateSender.close)
    wait_for(lambda: any(b"the last word" in g for g in got), 5, "the last status")
    sub.undeclare()
