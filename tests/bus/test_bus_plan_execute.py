"""Honest replies (issue 11, item 5): ``execute: true`` says what the bus said.

The whole chain in this process: the simulated arm, discovery, modelgen, the planner and the
actuator bus (tests/bus_rig.py), all on real Zenoh. A plan whose start is not where the arm
is gets planned, but the bus refuses it: the reply says ``executed: false`` with the bus's
reason, and ``moirs plan --execute`` exits 1 and prints it.
"""

from __future__ import annotations

import time
from collections.abc import Iterator

import pytest
import zenoh

from common.fabric import keys
from common.fabric.messages import PlanRequest, Trajectory
from common.fabric.service import Service, request
from moirs.cli import main as moirs_main
from services.modelgen.service import Modelgen
from services.planner.service import Planner
from tests.bus_rig import Rig, first_after, make_rig, wait_ready
from tests.conftest import wait_for

ROBOT = "abplan"
SEQUENCE = "H1-L3(pivot=90)-L3"


@pytest.fixture(scope="module")
def rig(zenoh_router) -> Iterator[tuple[Rig, Planner]]:
    sessions = [zenoh.open(zenoh_router.client_config()) for _ in range(2)]  # type: ignore[attr-defined]
    with (
        make_rig(zenoh_router, ROBOT, SEQUENCE) as r,
        Service(sessions[0], ROBOT, "modelgen", handle_signals=False) as gen_svc,
        Service(sessions[1], ROBOT, "planner", handle_signals=False) as plan_svc,
    ):
        gen = Modelgen(gen_svc)
        gen.start()
        gen_svc.subscribe(keys.discovery_sequence(ROBOT), gen.on_sample)
        gen.submit(SEQUENCE)
        planner = Planner(plan_svc)
        planner.start()
        deadline = time.monotonic() + 30.0
        while planner.model is None or r.status().reason.startswith("ready") is False:
            assert time.monotonic() < deadline, "the planner or the bus did not get the model"
            time.sleep(0.05)
        yield r, planner
    for session in sessions:
        session.close()


def _plan(rig: Rig, body: dict) -> Trajectory:
    return request(
        rig.client, keys.planner_plan(ROBOT), Trajectory, PlanRequest.from_dict(body), timeout_s=30
    )


def test_a_refused_plan_is_reported_as_refused(rig) -> None:
    r, _ = rig
    wait_ready(r, 10.0)
    reply = _plan(r, {"goal": {"joints": [0.3, 0.2, 0.1]}, "start": [1, 0, 0], "execute": True})
    assert reply.stats["executed"] is False
    bus = reply.stats["bus"]
    assert bus["accepted"] is False and "from the measured position of joint_1" in bus["reason"]
    assert bus["refusal"]["quantity"] == "start offset"
    assert r.status().state == "idle"  # nothing moved


def test_an_accepted_plan_is_reported_as_accepted(rig) -> None:
    r, _ = rig
    reply = _plan(r, {"goal": {"joints": [0.2, -0.2, 0.2]}, "execute": True})
    assert reply.stats["executed"] is True and reply.stats["bus"]["state"] == "executing"
    t0 = time.monotonic()
    r.wait_status(lambda s: s.reason == "trajectory done", 20.0, t0 - 5.0)


def test_moirs_plan_execute_exits_non_zero_with_the_reason(rig, zenoh_router, capsys) -> None:
    r, _ = rig
    # idle now (the bus's latest status), not an idle status some time before
    wait_for(lambda: r.status().state == "idle", 20.0, "the bus to be idle")
    common = ["--robot", ROBOT, "--connect", zenoh_router.endpoint]
    t_sent = time.monotonic()
    code = moirs_main(["plan", "--joints", "0.1,0.1,0.1", "--start", "1,0,0", "--execute", *common])
    err = capsys.readouterr().err
    assert code == 3  # refused by the system (moirs/exits.py)
    line = [x for x in err.splitlines() if x.startswith("moirs plan: error: the actuator bus")]
    assert len(line) == 1 and "from the measured position" in line[0]
    # The next plan starts where the arm is, on a bus done with the refusal: the refusal said
    # (idle, holding), and a position measured after it, which the planner starts from.
    t_refused, status = r.wait_status(lambda s: s.reason.startswith("refused"), 10.0, t_sent)
    assert status.state == "idle"
    assert first_after(r.lock, r.states, lambda _: True, t_refused, 5.0), "no joint state"
    code = moirs_main(["plan", "--joints", "0,0,0", "--execute", *common])
    assert code == 0 and "the actuator bus accepted it" in capsys.readouterr().out
