"""One model lifecycle (issue 21 item 1): the follower every service uses, and the board a
client reads readiness from.

Real Zenoh sessions on the test router: a stand-in discovery and modelgen publish with the
fabric's own ``LatestValues`` (as the real ones do), a service follows with
:class:`ModelFollower` and reports through :class:`StatusReporter`, and a client watches with
:class:`StatusBoard`. Every wait is on a status or a reply, never a sleep.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

import pytest
import zenoh

from common.fabric import keys
from common.fabric.exceptions import MoirsError
from common.fabric.lifecycle import LoadedModel, ModelFollower, ModelNotReady, StatusReporter
from common.fabric.messages import JSON_ENCODING, ModelInfo, Module, Sequence
from common.fabric.readiness import StatusBoard
from common.fabric.service import LatestValues, Service
from moirs.commands.up_story import UpConsole

ROBOT = "life3"


def _sequence(model_id: str, n: int, changes: tuple[str, ...] = ()) -> Sequence:
    modules = tuple(Module(i, i, "L", 1, 0.0, 0.0, f"s{i}") for i in range(1, n + 1))
    return Sequence("-".join(["L1"] * n), model_id, modules, changes=changes)


class World:
    """A stand-in discovery and modelgen on their own session, publishing as the real ones."""

    def __init__(self, session: zenoh.Session) -> None:
        self.discovery = Service(session, ROBOT, "discovery", handle_signals=False).__enter__()
        self.modelgen = Service(session, ROBOT, "modelgen", handle_signals=False).__enter__()
        self.chain = self.discovery.latest(keys.discovery_sequence(ROBOT))
        self.model: LatestValues = self.modelgen.latest(keys.model_all(ROBOT))

    def set_chain(self, model_id: str, n: int) -> None:
        self.chain.publish({keys.discovery_sequence(ROBOT): _sequence(model_id, n)})

    def set_model(self, model_id: str, n: int) -> None:
        info = ModelInfo(model_id, n, tuple(f"joint_{i}" for i in range(1, n + 1)))
        self.model.publish(
            {
                keys.model_urdf(ROBOT): (f"<robot name='{model_id}'/>", "application/xml"),
                keys.model_info(ROBOT): (info.to_json(), JSON_ENCODING),
            }
        )

    def close(self) -> None:
        self.discovery.__exit__(None, None, None)
        self.modelgen.__exit__(None, None, None)


def test_a_follower_loads_reports_and_follows_the_chain(
    zenoh_session: Callable[[], zenoh.Session],
) -> None:
    world = World(zenoh_session())
    client = zenoh_session()
    loads: list[str | None] = []
    release = threading.Event()

    def load(model: LoadedModel | None) -> None:
        loads.append(model.model_id if model else None)
        if model is not None and model.model_id == "mod2-aaaa":
            release.wait(30)  # a slow load: the service says "loading" meanwhile
        if model is not None and model.model_id == "mod9-bad":
            raise MoirsError("model mod9-bad: joint_9 has no limits")

    try:
        world.set_chain("mod2-aaaa", 2)
        world.set_model("mod2-aaaa", 2)
        with (
            Service(zenoh_session(), ROBOT, "planner", handle_signals=False) as svc,
            StatusBoard(client, ROBOT) as board,
        ):
            status = StatusReporter(svc)
            follower = ModelFollower(svc, status, on_model=load).start()

            def state() -> tuple[str, str | None]:
                s = board.statuses().get("planner")
                return (s.state, s.model_id) if s else ("none", None)

            _until(lambda: state() == ("loading", "mod2-aaaa"), "loading the first model")
            with pytest.raises(ModelNotReady) as stale:
                follower.wait_current(0.3)
            assert stale.value.kind == "stale_model" and "mod2-aaaa" in str(stale.value)
            release.set()
            model = follower.wait_current(30)
            assert model.model_id == "mod2-aaaa" and model.urdf == "<robot name='mod2-aaaa'/>"
            assert model.generation == 1 and model.info.dof == 2
            assert board.wait_ready(["planner", "discovery"], 30, silent_s=0.0) == "mod2-aaaa"

            # The chain moves on before modelgen does: the old model is not current any more.
            world.set_chain("mod3-bbbb", 3)
            _until(lambda: state() == ("loading", "mod3-bbbb"), "loading the chain's new model")
            assert "waiting for modelgen" in board.statuses()["planner"].reason
            assert follower.superseded(model)
            with pytest.raises(ModelNotReady, match="still loading"):
                follower.current()
            world.set_model("mod3-bbbb", 3)
            assert follower.wait_current(30).model_id == "mod3-bbbb"
            assert board.wait_ready(["planner"], 30) == "mod3-bbbb"

            # A model the service cannot take up is a fault, with the service's own words.
            world.set_chain("mod9-bad", 9)
            world.set_model("mod9-bad", 9)
            _until(lambda: state() == ("fault", "mod9-bad"), "the fault")
            assert board.statuses()["planner"].reason == "model mod9-bad: joint_9 has no limits"
            _until(lambda: loads[-1] is None, "on_load(None) after the failed load")
            # Tried again when modelgen announces it again (as a restarted modelgen does), once,
            # and dropped again; a wake with no new announcement (the chain put again) is not a
            # reason to load it again.
            tries = loads.count("mod9-bad")
            world.set_chain("mod9-bad", 9)
            names = tuple(f"joint_{i}" for i in range(1, 10))
            client.put(keys.model_info(ROBOT), ModelInfo("mod9-bad", 9, names).to_json())
            _until(lambda: loads.count("mod9-bad") > tries, "the retry on the announcement")
            _until(lambda: loads[-1] is None, "on_load(None) after the failed retry")
            assert loads.count("mod9-bad") == tries + 1, loads
            with pytest.raises(TimeoutError, match="planner: fault"):
                board.wait_ready(["planner"], 0.5)

            # An empty chain: the model is withdrawn, the service waits, requests refuse at once.
            world.chain.clear()
            world.model.clear()
            _until(lambda: state() == ("waiting", None), "waiting on an empty chain")
            began = time.monotonic()
            with pytest.raises(ModelNotReady) as empty:
                follower.wait_current(20)
            assert empty.value.kind == "no_model" and "chain is empty" in str(empty.value)
            assert time.monotonic() - began < 5  # at once, not after the 20 s
            # the withdrawal reaches on_load just after the status says waiting
            _until(lambda: loads[-1] is None, "the withdrawal's on_load")
            assert loads[:2] == ["mod2-aaaa", "mod3-bbbb"]
    finally:
        world.close()


def test_a_board_names_who_is_not_ready_and_counts_silent_services_out(
    zenoh_session: Callable[[], zenoh.Session],
) -> None:
    robot = "life4"
    server, client = zenoh_session(), zenoh_session()
    with (
        Service(server, robot, "discovery", handle_signals=False) as discovery,
        Service(server, robot, "sim", handle_signals=False) as sim,
        Service(server, robot, "legacy", handle_signals=False),
        StatusBoard(client, robot) as board,
    ):
        discovery.latest(keys.discovery_sequence(robot)).publish(
            {keys.discovery_sequence(robot): _sequence("mod1-cccc", 1, ("module 1 L1 plugged",))}
        )
        sim_status = StatusReporter(sim)
        sim_status.report("ready", "mod1-dddd", "simulating something else")
        _until(lambda: board.current_model_id() == "mod1-cccc", "the chain")
        assert board.chain is not None and board.chain.changes == ("module 1 L1 plugged",)
        with pytest.raises(TimeoutError) as late:
            board.wait_ready(["sim", "legacy"], 0.5)
        assert "sim: ready on mod1-dddd, not on mod1-cccc" in str(late.value)
        assert "legacy: no status yet" in str(late.value)
        sim_status.report("ready", "mod1-cccc", "simulating L1")
        # legacy is alive and says nothing: counted out once silent long enough
        assert board.wait_ready(["sim", "legacy"], 30, silent_s=0.2) == "mod1-cccc"
        assert board.silent(["sim", "legacy"], 0.2) == ["legacy"]
        assert board.ready_on(["sim", "nobody"]) is None  # not running: never ready


def test_the_console_tells_each_chain_change_and_ties_model_ready_to_it(
    zenoh_session: Callable[[], zenoh.Session],
) -> None:
    robot = "life5"
    server, client = zenoh_session(), zenoh_session()
    lines: list[str] = []
    console = UpConsole(["sim", "discovery"], emit=lines.append)
    with (
        Service(server, robot, "discovery", handle_signals=False) as discovery,
        Service(server, robot, "sim", handle_signals=False) as sim,
        StatusBoard(client, robot, on_change=console.on_change) as board,
    ):
        console.attach(board)
        chain = discovery.latest(keys.discovery_sequence(robot))
        sim_status, discovery_status = StatusReporter(sim), StatusReporter(discovery)
        sim_status.report("ready", "mod2-eeee", "simulating L1-L1")
        discovery_status.report("loading", "mod2-eeee", "enumerating")
        chain.publish(
            {keys.discovery_sequence(robot): _sequence("mod2-eeee", 2, ("module 2 L1 plugged",))}
        )
        _until(lambda: any(line.startswith("chain:") for line in lines), "the chain line")
        assert not any(line.startswith("model ready") for line in lines)  # discovery loading
        discovery_status.report("ready", "mod2-eeee", "published")
        info = ModelInfo("mod2-eeee", 2, ("joint_1", "joint_2"), sequence="L1-L1")
        discovery.latest(keys.model_all(robot)).publish({keys.model_info(robot): info})
        _until(lambda: any(line.startswith("model ready") for line in lines), "model ready")
        sim_status.report("fault", "mod2-eeee", "module 2: CAN transceiver off")
        _until(lambda: any("fault" in line for line in lines), "the fault line")
        chain.clear()
        discovery_status.report("waiting", None, "chain empty: module 1 L1 lost: no heartbeat")
        _until(lambda: lines[-1].startswith("chain: empty"), "the empty chain")
        assert lines[-1] == "chain: empty: module 1 L1 lost: no heartbeat"
    assert lines[0] == "chain: module 2 L1 plugged: L1-L1 (2 modules)", lines
    ready = next(line for line in lines if line.startswith("model ready"))
    assert ready.startswith("model ready: L1-L1  model id mod2-eeee  (2 DoF), ")
    assert ready.endswith(' s after "module 2 L1 plugged"')
    assert "sim: fault on mod2-eeee: module 2: CAN transceiver off" in lines
    assert sum(line.startswith("model ready") for line in lines) == 1


def _until(predicate: Callable[[], bool], what: str, timeout_s: float = 30.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.01)
