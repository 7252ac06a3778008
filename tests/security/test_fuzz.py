"""Fuzzing as a test (issue 14 item 5): every subscribed key and every queryable, real services.

The simulated chain, discovery, modelgen, the planner, the simulator's plug/unplug control and the
actuator bus run in this process on real Zenoh sessions (tests/bus_rig.py). For each key a
seeded hypothesis run sends at least 1,000 hostile payloads: a good message with one leaf
replaced by a hostile value (1e400, -1e400, 10**400 written out, NaN, huge and negative numbers,
wrong-length arrays, empty and unicode strings, wrong types), a field deleted, nesting 40 deep,
or plain garbage bytes. Every one is bad by construction. Expected: no service fails by a bug
(``Service.failed`` stays 0), each payload the message layer rejects is rejected by every
service that decodes the key (counted) or answered ``bad_request`` (queries), no query is
answered ``internal``, and the arm never moves.
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
import pytest
import zenoh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from common.fabric import keys
from common.fabric.exceptions import MessageError
from common.fabric.messages import (
    JointState,
    Message,
    ModelInfo,
    PlanRequest,
    Plug,
    Scene,
    Sequence,
    Stop,
    Trajectory,
    Unplug,
)
from common.fabric.service import Service, request
from moirs.harness import get_bytes
from services.modelgen.service import Modelgen
from services.planner.service import Planner
from simulator.chain import SimChain
from simulator.control import SimControl
from tests.bus_rig import Rig, make_rig, wait_ready
from tests.conftest import wait_for

pytestmark = pytest.mark.slow

ROBOT = "fuzz"
SEQUENCE = "H1-L3(pivot=90)-L3"
EXAMPLES = 1000
#: the arm "does not move": measured joints stay this close to where they were
STILL_RAD = 0.005

#: number literals no finite double holds, or that are no JSON number at all, written raw
RAW_TOKENS = ["1e400", "-1e400", "1" + "0" * 400, "-" + "9" * 310, "NaN", "Infinity", "-Infinity"]
HOSTILE = st.one_of(
    st.sampled_from(RAW_TOKENS).map(lambda t: Raw(t)),
    # far outside any arm's limits, so that no hostile trajectory is a feasible one by chance
    st.sampled_from([1e308, -1e308, 1e30, -1e30, 2**63, -(2**63), 10**30, -3600.0, 1e6]),
    st.sampled_from(["", " ", "\u202e", "Ł1", "\U0001f916", "\x00", "a" * 600, "H1-", "L9", "H"]),
    st.text(min_size=1, max_size=12).map(lambda s: "\u00e9" + s),  # never a valid unit or id
    st.lists(st.floats(-1e3, 1e3, allow_nan=False), max_size=0).map(list),  # []
    st.lists(st.floats(-1e3, 1e3, allow_nan=False), min_size=7, max_size=9),  # wrong length
    st.just([1.0]),
    st.none(),
    st.booleans(),
    st.just({}),
    st.just({"x": [1, 2]}),
)


@dataclass(frozen=True)
class Raw:
    """A literal written into the JSON text as is (``1e400`` is no Python value)."""

    token: str


def _paths(value: Any, path: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
    out = [path] if path else []
    if isinstance(value, dict):
        for k, v in value.items():
            out += _paths(v, (*path, k))
    elif isinstance(value, list):
        for i, v in enumerate(value):
            out += _paths(v, (*path, i))
    return out


def _replace(value: Any, path: tuple[Any, ...], new: Any, delete: bool = False) -> Any:
    if not path:
        return new
    head, rest = path[0], path[1:]
    copy: Any = dict(value) if isinstance(value, dict) else list(value)
    if delete and not rest:
        del copy[head]
    else:
        copy[head] = _replace(copy[head], rest, new, delete)
    return copy


def _encode(obj: Any) -> bytes:
    raws: list[str] = []

    def default(o: Any) -> Any:
        if isinstance(o, Raw):
            raws.append(o.token)
            return f"@@RAW{len(raws) - 1}@@"
        raise TypeError(o)

    text = json.dumps(obj, default=default)
    for i, token in enumerate(raws):
        text = text.replace(f'"@@RAW{i}@@"', token)
    return text.encode()


def hostile_payloads(base: dict[str, Any], keep: tuple[str, ...] = ()) -> st.SearchStrategy[bytes]:
    """Payloads derived from the good message ``base``, each bad by construction.

    Fields in ``keep`` are never deleted (the plan request's wrong ``model_id`` is what keeps a
    request with no hostile value left from being planned).
    """
    paths = [p for p in _paths(base) if p[0] not in keep or len(p) > 1]
    replaced = st.tuples(st.sampled_from(paths), HOSTILE).map(
        lambda pv: _encode(_replace(base, pv[0], pv[1]))
    )
    deleted = st.sampled_from([p for p in paths if isinstance(p[-1], str)]).map(
        lambda p: _encode(_replace(base, p, None, delete=True))
    )
    deep = st.sampled_from(paths).map(
        lambda p: _encode(_replace(base, p, json.loads("[" * 40 + "]" * 40)))
    )
    garbage = st.one_of(
        st.binary(max_size=64),
        st.sampled_from([b"", b"null", b"[]", b"1e400", b"[" * 10_000 + b"]" * 10_000]),
        st.text(max_size=32).map(str.encode),
    )
    return st.one_of(replaced, replaced, replaced, deleted, deep, garbage)


def _rejected_locally(message_type: type[Message], data: bytes) -> bool:
    """True if the message layer refuses ``data``; never any other exception than MessageError."""
    try:
        message_type.from_json(data)
    except MessageError:
        return True
    return False


@dataclass
class System:
    rig: Rig
    services: dict[str, Service]
    planner: Planner
    sim_control: SimControl
    model_id: str
    motion: Motion


@pytest.fixture(scope="module")
def system(zenoh_router) -> Iterator[System]:
    with make_rig(zenoh_router, ROBOT, SEQUENCE) as rig:
        sessions = [zenoh.open(zenoh_router.client_config()) for _ in range(3)]
        sim_session, gen_session, planner_session = sessions
        try:
            with (
                Service(sim_session, ROBOT, "sim", handle_signals=False) as sim_svc,
                Service(gen_session, ROBOT, "modelgen", handle_signals=False) as gen_svc,
                Service(planner_session, ROBOT, "planner", handle_signals=False) as planner_svc,
                SimControl(sim_svc, rig.chain) as control,
            ):
                gen = Modelgen(gen_svc)
                gen.start()
                gen_svc.subscribe(keys.discovery_sequence(ROBOT), gen.on_sample)
                gen.submit(str(rig.chain.sequence))
                planner = Planner(planner_svc, model_timeout_s=2.0)
                planner.start()
                model_id = wait_ready(rig, timeout_s=30).model_id
                wait_for(
                    lambda: planner.model is not None, timeout_s=60, what="the planner's model"
                )
                assert rig.service is not None
                services = {
                    "sim": sim_svc,
                    "modelgen": gen_svc,
                    "planner": planner_svc,
                    "bus": rig.service.service,
                }
                motion = Motion(rig.chain)
                try:
                    yield System(rig, services, planner, control, model_id, motion)
                finally:
                    motion.close()
        finally:
            for session in sessions:
                session.close()


def _base(key: str, system: System) -> tuple[type[Message], dict[str, Any]]:
    """The message type of ``key`` and a good message of it, for the rig's arm."""
    q0 = [0.0, 0.0, 0.0]
    names = ["joint_1", "joint_2", "joint_3"]
    bases: dict[str, tuple[type[Message], dict[str, Any]]] = {
        "sim/plug": (Plug, {"unit": "L1"}),
        "sim/unplug": (Unplug, {"position": 3}),
        "bus/trajectory": (
            Trajectory,
            {
                "model_id": system.model_id,
                "joint_names": names,
                "points": [
                    {"t": 0.0, "q": q0, "v": [0.0] * 3, "a": [0.0] * 3},
                    {"t": 1.0, "q": q0, "v": [0.0] * 3, "a": [0.0] * 3},
                ],
            },
        ),
        "bus/stop": (Stop, {"reason": "fuzz"}),
        "model/info": (
            ModelInfo,
            {
                "model_id": system.model_id,
                "dof": 3,
                "joint_names": names,
                "sequence": SEQUENCE,
                "limits": [{"lower": -3.0, "upper": 3.0, "velocity": 1.0, "effort": 10.0}] * 3,
            },
        ),
        "discovery/sequence": (
            Sequence,
            {
                "sequence": SEQUENCE,
                "model_id": system.model_id,
                "modules": [
                    {
                        "position": 1,
                        "node_id": 1,
                        "kind": "H",
                        "unit": 1,
                        "pivot": 0.0,
                        "port": 0.0,
                        "serial": "S1",
                    },
                ],
            },
        ),
        "scene": (
            Scene,
            {
                "obstacles": [
                    {
                        "name": "box",
                        "shape": "box",
                        "size": [0.1, 0.1, 0.1],
                        "pose": {"position": [2.0, 2.0, 0.0]},
                    }
                ]
            },
        ),
        "bus/joint_states": (
            JointState,
            {"stamp_ns": 1, "name": names, "position": q0, "velocity": q0, "effort": q0},
        ),
        # the planner checks the model id first: a hostile plan never gets as far as moving
        "planner/plan": (
            PlanRequest,
            {
                "goal": {"joints": [0.3, 0.2, 0.1]},
                "start": q0,
                "execute": True,
                # model_wait 0: a request for a model the planner has not seen waits for it
                # (issue 21) by default, 3 s; the wrong id is refused at once here
                "options": {"planner": "RRTConnect", "model_wait": 0},
                "model_id": "not-the-model",
            },
        ),
    }
    return bases[key]


#: subscribed key suffix -> the services that decode it (and so count each bad one)
SUBSCRIBED = {
    "sim/plug": ("sim",),
    "sim/unplug": ("sim",),
    "bus/trajectory": ("bus",),
    "bus/stop": ("bus",),
    "model/info": ("bus", "planner"),
    "discovery/sequence": ("bus", "modelgen"),
    "scene": ("planner",),
}
# bus/joint_states is not decoded per sample by anyone here: the planner keeps the newest
# (common.fabric.latest) and decodes it per plan; test_fuzz_joint_states checks that.
#: queryable key suffix (all payloads are requests: hostile ones must get a clean answer)
QUERYABLES = (
    "planner/plan",
    "scene",
    "discovery/sequence",
    "model/info",
    "bus/status",
    "sim/plug",  # commands as queries (issue 21 item 4): hostile ones get a clean answer
    "sim/unplug",
)

FUZZ = settings(
    max_examples=EXAMPLES,
    derandomize=True,
    deadline=None,
    database=None,
    suppress_health_check=list(HealthCheck),
)


class Motion:
    """How far the simulated axes move (their own positions, not spoofable joint states)."""

    def __init__(self, chain: SimChain) -> None:
        self.chain = chain
        self.samples = 0
        self._stop = threading.Event()
        self._reset()
        self._thread = threading.Thread(target=self._run, daemon=True, name="fuzz-motion")
        self._thread.start()

    def _positions(self) -> np.ndarray:
        return np.array([m.drive.axis.actual()[0] for m in self.chain.modules])

    def _reset(self) -> None:
        self.origin, self.moved = self._positions(), 0.0

    def _run(self) -> None:
        while not self._stop.wait(0.01):
            self.moved = max(self.moved, float(np.max(np.abs(self._positions() - self.origin))))
            self.samples += 1

    def since_reset(self) -> float:
        moved = self.moved
        self._reset()
        return moved

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=1.0)


def _still(system: System, since: float) -> None:
    moved = system.motion.since_reset()
    assert moved < STILL_RAD, f"the arm moved {moved:.4f} rad on hostile input"


@pytest.mark.parametrize("suffix", list(SUBSCRIBED))
def test_fuzz_subscribed_key(system: System, suffix: str) -> None:
    key = f"{keys.prefix(ROBOT)}/{suffix}"
    message_type, base = _base(suffix, system)
    decoders = [system.services[name] for name in SUBSCRIBED[suffix]]
    before = {id(s): (s.rejected, s.failed) for s in decoders}
    # Blocking, as every moirs client puts commands (common.fabric.service.put): the test is
    # that each bad payload is rejected, not that a congested link drops some of them first
    publisher = system.rig.client.declare_publisher(
        key, congestion_control=zenoh.CongestionControl.BLOCK
    )
    sent = bad = 0
    started = time.monotonic()
    handled0 = system.sim_control.handled

    def one(data: bytes) -> None:
        nonlocal sent, bad
        is_bad = _rejected_locally(message_type, data)
        if suffix == "bus/stop" and not data:
            is_bad = False  # an empty stop is a stop, by design (issue 20): nothing to reject
        bad += is_bad
        publisher.put(data)
        sent += 1
        if suffix.startswith("sim/") and sent % SimControl.RING == 0:
            # the simulator's ring holds RING commands: let it drain, or Zenoh drops them
            target = handled0 + sent
            wait_for(lambda: system.sim_control.handled >= target, timeout_s=30, poll_s=0.001)
        if suffix in ("bus/trajectory", "bus/stop") and is_bad:
            # every stop, even a malformed one, stops and latches (issue 20) and says so on
            # bus/status; a client waits for that answer before the next one, as for a
            # trajectory
            # the bus checks MAX_WAITING trajectories at a time and refuses more at once,
            # undecoded (on bus/status): a client waits for its answer before the next one
            svc, target = decoders[0], before[id(decoders[0])][0] + bad
            wait_for(lambda: svc.rejected >= target, timeout_s=30, poll_s=0.001)

    try:
        for data in _draw(hostile_payloads(base)):
            one(data)
        # every bad one rejected by every decoder, each with its own count
        for svc in decoders:
            rejected0, _ = before[id(svc)]
            wait_for(
                lambda svc=svc, rejected0=rejected0: svc.rejected - rejected0 >= bad,
                timeout_s=30,
                what=f"{svc.name} to reject the {bad} bad payloads on {suffix}",
            )
    finally:
        publisher.undeclare()
    assert sent >= EXAMPLES
    for svc in decoders:
        rejected0, failed0 = before[id(svc)]
        assert svc.failed == failed0, f"{svc.name} failed by a bug on {suffix}"
        if suffix.startswith("sim/") or suffix == "bus/trajectory":
            # bad by construction, all of them: each is rejected, not only the undecodable
            assert svc.rejected - rejected0 >= bad
    if suffix.startswith("sim/"):
        assert str(system.rig.chain.sequence) == SEQUENCE
    if suffix == "discovery/sequence":
        # The hostile sequences that parse made modelgen build other models, or withdraw its
        # model for one it cannot build, and which came last depends on how its worker
        # coalesced them. Discovery's own word comes last, as on a real chain: re-put what
        # its queryable serves, and the planner is back on the chain's model.
        real = get_bytes(system.rig.client, key, timeout_s=10.0)
        assert real is not None
        system.rig.client.put(key, real, congestion_control=zenoh.CongestionControl.BLOCK)
        wait_for(
            lambda: (
                system.planner.model is not None
                and system.planner.model.model_id == system.model_id
            ),
            timeout_s=60,
            what="the planner back on the chain's model",
        )
    _still(system, started)


def _draw(strategy: st.SearchStrategy[bytes]) -> list[bytes]:
    """The 1,000 derandomized payloads of ``strategy``, drawn before any is sent: hypothesis
    between two sends costs more than the service's answer (a fuzz of 1,000 took 10-18 s)."""
    drawn: list[bytes] = []

    @FUZZ
    @given(strategy)
    def draw(data: bytes) -> None:
        drawn.append(data)

    draw()
    return drawn


#: queries in flight at once: the round trips overlap (the simulator's command ring holds 8)
QUERY_WINDOW = 4
_query_payloads: list[bytes] = []


def _hostile_requests(system: System) -> list[bytes]:
    """The hostile query payloads, made once: every queryable gets the same derandomized
    1,000 (they are all plan requests), so hypothesis draws them once, not once per key."""
    if not _query_payloads:
        _, base = _base("planner/plan", system)  # what a query payload may carry
        _query_payloads.extend(_draw(hostile_payloads(base, keep=("model_id", "options"))))
    return _query_payloads


def test_fuzz_joint_states_never_reach_a_plan(system: System) -> None:
    """Hostile joint states, read by the planner as it would for a plan now and then: no read
    raises, every one is a valid state or none, and once the bus's stream is newest again a
    plan with no start starts from the measured pose."""
    key = keys.bus_joint_states(ROBOT)
    _, base = _base("bus/joint_states", system)
    planner, svc = system.planner, system.services["planner"]
    failed0, started = svc.failed, time.monotonic()
    publisher = system.rig.client.declare_publisher(
        key, congestion_control=zenoh.CongestionControl.BLOCK
    )
    read = 0
    try:
        for i, data in enumerate(_draw(hostile_payloads(base))):
            publisher.put(data)
            if i % 10 == 0:  # a plan's read, between the bus's states and the hostile ones
                state = planner.joint_state
                assert state is None or isinstance(state, JointState)
                read += state is not None
    finally:
        publisher.undeclare()
    assert read > 0
    # The bus's own state: stamped by its clock now (a hostile one the rig received is not).
    assert planner.model is not None
    names = list(planner.model.joint_names)

    def the_bus_newest() -> bool:
        s = planner.joint_state
        return s is not None and list(s.name) == names and abs(s.stamp_ns - time.time_ns()) < 5e9

    wait_for(the_bus_newest, 10.0, "the bus's joint state newest again")
    state = planner.joint_state
    assert state is not None
    q = list(state.position)
    plan = request(
        system.rig.client,
        keys.planner_plan(ROBOT),
        Trajectory,
        PlanRequest.from_dict(
            {"goal": {"joints": list(q)}, "model_id": system.model_id, "options": {"model_wait": 5}}
        ),
        timeout_s=30.0,
    )
    assert np.allclose(plan.points[0].q, q, atol=0.01)  # from the arm, not a hostile state
    assert svc.failed == failed0
    _still(system, started)


@pytest.mark.parametrize("suffix", QUERYABLES)
def test_fuzz_queryable(system: System, suffix: str) -> None:
    key = f"{keys.prefix(ROBOT)}/{suffix}"
    message_type, _ = _base("planner/plan", system)
    payloads = _hostile_requests(system)
    kinds: dict[str, int] = {}
    sent = 0
    started = time.monotonic()
    for first in range(0, len(payloads), QUERY_WINDOW):
        window = payloads[first : first + QUERY_WINDOW]
        pending = [system.rig.client.get(key, payload=data, timeout=10.0) for data in window]
        for data, replies_of in zip(window, pending, strict=True):
            bad = _rejected_locally(message_type, data)
            replies = list(replies_of)
            assert replies, f"no answer on {key} to {data[:80]!r}"
            for reply in replies:
                if reply.err is not None:
                    error = json.loads(reply.err.payload.to_bytes())["error"]
                    kinds[error["kind"]] = kinds.get(error["kind"], 0) + 1
                    assert error["kind"] != "internal", error
                    if suffix == "planner/plan" and bad:
                        assert error["kind"] == "bad_request", (data[:80], error)
                else:
                    assert suffix != "planner/plan", "a hostile plan request was planned"
            sent += 1
    assert sent >= EXAMPLES
    if suffix == "planner/plan":
        assert kinds.get("bad_request", 0) > 0
    for svc in system.services.values():
        assert svc.failed == 0, f"{svc.name} failed by a bug"
    _still(system, started)
