"""The stop under a flood, with every part in its own process, as ``moirs up`` deploys them.

``bench/bench_bus_safety.py --issue20`` measures the stop on the in-process rig: router,
simulator with its 1 kHz dynamics, discovery, the bus and the flooding client share one
process and so one GIL, and the client's own 115 MB of puts compete with the bus for it.
Here the cell is ``moirs up`` (router, simulator, discovery, modelgen, planner) and the
actuator bus as a process of its own (:class:`bench_cpu.Cell`, the 6-DoF arm), and this
process is the operator who stops, as a user's program would be; a second process sends the
flood (another client).

``--floods`` times, while every joint moves: 18 trajectories of 50,000 points (6.4 MB of JSON
each, a wrong model id, put as a client puts them: blocking congestion control), a probe
trajectory for the right model, then ``bus/stop`` (``common.fabric.service.put``: stamped,
real-time priority). Measured at this client: the time from the stop's put to the bus's status
naming it; to the first RPDO1 of node 1 on the CAN keys whose step is smaller than the step
before it (deceleration); the longest gap between joint states around the stop; whether the
probe ever started; the bus's missed cycles (``status/actuator_bus``) over the run.

Goal (issue 20): the stop's status in <= 20 ms, deceleration starting within one cycle.

Run: ``python bench/bench_stop_flood.py [--floods 10] [--port 21400] [--spin N] [--spin-nice K]``
(``--spin N``: N processes spinning on the cores meanwhile, for a busy machine, at niceness K).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import multiprocessing.synchronize
import os
import sys
import tempfile
import threading
import time
from pathlib import Path

import can
import numpy as np
import zenoh

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "bench"))

from bench_cpu import ROBOT, SEQUENCE, Cell, back_and_forth  # noqa: E402

from common.canbus.objects import COB_RPDO1, POSITION_UNITS_PER_RAD  # noqa: E402
from common.fabric import keys  # noqa: E402
from common.fabric.messages import Stop  # noqa: E402
from common.fabric.service import command, put  # noqa: E402
from tests.bus_rig import first_after, ruckig_trajectory  # noqa: E402

GOAL_STATUS_MS = 20.0
FLOOD = 18
POINTS = 50_000


def _spin(niceness: int = 0) -> None:
    os.nice(niceness)
    while True:
        pass


def _flooder(
    endpoint: str,
    go: multiprocessing.synchronize.Event,
    done: multiprocessing.synchronize.Event,
) -> None:
    """Another client: on each ``go``, 18 maximum-size trajectories put as a client puts them."""
    from common.fabric.zenoh_conf import make_config

    big = _big("mod6-000000000000")
    with zenoh.open(make_config(mode="client", connect=[endpoint])) as session:
        publisher = session.declare_publisher(
            keys.bus_trajectory(ROBOT), congestion_control=zenoh.CongestionControl.BLOCK
        )
        while True:
            go.wait()
            go.clear()
            for _ in range(FLOOD):
                publisher.put(big)
            done.set()


class Watch:
    """The bus's statuses, joint states and node 1's RPDO1 targets, stamped on arrival."""

    def __init__(self, session: zenoh.Session) -> None:
        self.lock = threading.Lock()
        self.statuses: list[tuple[float, dict]] = []
        self.states: list[float] = []
        self.rpdo: list[tuple[float, float]] = []
        session.declare_subscriber(keys.bus_status(ROBOT), self._on_status)
        session.declare_subscriber(keys.bus_joint_states(ROBOT), self._on_state)
        self.sniffer = can.Bus(
            interface="zenoh", channel=f"moirs/{ROBOT}/can", zenoh_session=session,
            can_filters=[{"can_id": COB_RPDO1 + 1, "can_mask": 0x7FF}],
        )  # fmt: skip
        self.notifier = can.Notifier(self.sniffer, [self._on_frame])

    def _on_status(self, sample: zenoh.Sample) -> None:
        with self.lock:
            self.statuses.append((time.monotonic(), json.loads(sample.payload.to_bytes())))

    def _on_state(self, sample: zenoh.Sample) -> None:
        with self.lock:
            self.states.append(time.monotonic())

    def _on_frame(self, msg: can.Message) -> None:
        if msg.arbitration_id == COB_RPDO1 + 1 and len(msg.data) == 4:
            target = int.from_bytes(msg.data, "little", signed=True) / POSITION_UNITS_PER_RAD
            with self.lock:
                self.rpdo.append((time.monotonic(), target))

    def wait_status(self, pred, after: float, timeout_s: float = 10.0) -> tuple[float, dict]:  # type: ignore[no-untyped-def]
        found = first_after(self.lock, self.statuses, pred, after, timeout_s, 0.001)
        if found is None:
            raise TimeoutError(f"no such bus status in {timeout_s} s; last {self.statuses[-1:]}")
        return found

    def quiet(self, seconds: float, timeout_s: float = 60.0) -> None:
        """Until no bus status has come for ``seconds``."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self.lock:
                last = self.statuses[-1][0] if self.statuses else 0.0
            if time.monotonic() - last > seconds:
                return
            time.sleep(0.1)

    def close(self) -> None:
        self.notifier.stop()
        self.sniffer.shutdown()


def _big(model_id: str) -> bytes:
    point = {"q": [0.1234567890123456] * 6, "v": [0.0] * 6, "a": [0.0] * 6}
    return json.dumps(
        {"model_id": model_id, "joint_names": [f"joint_{i + 1}" for i in range(6)],
         "points": [{"t": i * 0.01, **point} for i in range(POINTS)]}
    ).encode()  # fmt: skip


def _decel_ms(rpdo: list[tuple[float, float]], t_stop: float) -> float:
    """From the stop's put to the first RPDO1 after it whose step is smaller than the last
    (the motion cruises then: its steps are equal until the stop's first one)."""
    t = np.array([r[0] for r in rpdo])
    x = np.array([r[1] for r in rpdo])
    step = np.abs(np.diff(x))
    for i in np.flatnonzero(t[1:] > t_stop):
        if i > 0 and step[i] < step[i - 1] - 1e-6:
            return float(t[i + 1] - t_stop) * 1e3
    return float("nan")


def run(cell: Cell, watch: Watch, floods: int, flooder: tuple) -> dict[str, list[float]]:  # type: ignore[type-arg]
    out: dict[str, list[float]] = {"status": [], "decel": [], "gap": [], "probe": []}
    model_id = cell.status()["model_id"]
    go, done = flooder
    for _ in range(floods):
        q0 = np.array(cell.states[-1]["position"])
        q1 = q0.copy()
        q1[0] += -2.0 if q0[0] > 0 else 2.0
        # joint 1 cruises at 0.6 rad/s for about 3 s: the stop's first shorter step is its own
        motion, _ = ruckig_trajectory(model_id, q0, q1, v_max=0.6)
        t_move = time.monotonic()
        for _ in range(60):  # the last flood's stragglers may still fill the bus's queue
            ack = command(cell.session, keys.bus_trajectory(ROBOT), motion, timeout_s=30.0)
            if ack.accepted or "already waiting" not in ack.reason:
                break
            time.sleep(0.5)
        if not ack.accepted:
            raise RuntimeError(f"the motion was refused: {ack.reason}")
        time.sleep(0.5)
        done.clear()
        go.set()
        if not done.wait(60.0):  # the flood is on its way (its last put returned)
            raise RuntimeError("the flooder did not send its flood in 60 s")
        probe = back_and_forth(model_id, q0, 4.0, 100)  # refused or cancelled, never run
        put(cell.session, keys.bus_trajectory(ROBOT), probe)
        t_stop = time.monotonic()
        put(cell.session, keys.bus_stop(ROBOT), Stop("flood"))
        t_answer, _ = watch.wait_status(lambda s: "flood" in s["reason"], t_stop)
        out["status"].append((t_answer - t_stop) * 1e3)
        watch.wait_status(lambda s: s["state"] == "idle", t_stop)
        watch.quiet(1.5)  # the flood drains (each refused: cancelled by the stop)
        with watch.lock:
            rpdo = [r for r in watch.rpdo if r[0] > t_move]
            stamps = [t for t in watch.states if t > t_stop - 0.5]
            statuses = [s for t, s in watch.statuses if t > t_answer]
        out["decel"].append(_decel_ms(rpdo, t_stop))
        out["gap"].append(float(np.diff(stamps).max()) * 1e3 if len(stamps) > 1 else float("nan"))
        out["probe"].append(
            float(
                any(
                    s["state"] == "executing" and s["reason"].startswith("trajectory of")
                    for s in statuses
                )
            )
        )
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--floods", type=int, default=10)
    parser.add_argument("--port", type=int, default=21400)
    parser.add_argument("--spin", type=int, default=0, help="spinning processes meanwhile")
    parser.add_argument(
        "--spin-nice",
        type=int,
        default=0,
        metavar="N",
        help="the spinners' niceness (default 0, the cell's own: equal priority; 10: the "
        "cell above the background load, as `nice` or systemd's Nice= would put it)",
    )
    args = parser.parse_args()
    spinners = [
        multiprocessing.Process(target=_spin, args=(args.spin_nice,), daemon=True)
        for _ in range(args.spin)
    ]
    with tempfile.TemporaryDirectory(prefix="moirs-flood-") as tmp:
        cell = Cell(args.port, 100.0, True, Path(tmp))
        watch = Watch(cell.session)
        # spawned, not forked: a fork of a process with a Zenoh runtime has none that works
        spawn = multiprocessing.get_context("spawn")
        go, done = spawn.Event(), spawn.Event()
        flood = spawn.Process(target=_flooder, args=(cell.endpoint, go, done), daemon=True)
        spinners.append(flood)
        try:
            cell.wait_ready(90.0)
            flood.start()
            for p in spinners[:-1]:
                p.start()
            load0 = os.getloadavg()[0]
            before = cell.timing()
            out = run(cell, watch, args.floods, (go, done))
            after = cell.timing()
            load1 = os.getloadavg()[0]
        finally:
            for p in spinners:
                p.terminate()
            watch.close()
            cell.close()
    status, decel = np.array(out["status"]), np.array(out["decel"])
    missed = after.get("missed_cycles", 0) - before.get("missed_cycles", 0)
    cycles = after.get("cycles", 0) - before.get("cycles", 0)
    print(
        f"# stop under a flood, separate processes, {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, "
        f"{SEQUENCE} at 100 Hz, {args.spin} spinning processes (nice {args.spin_nice}), load {load0:.1f} -> {load1:.1f}\n"
        f"{args.floods} floods of {FLOOD} x {len(_big('x')) / 1e6:.1f} MB, then bus/stop:\n"
        f"  stop's status at the client: median {np.median(status):.1f} ms, worst "
        f"{status.max():.1f} ms (goal <= {GOAL_STATUS_MS:g} ms: "
        f"{'met' if status.max() <= GOAL_STATUS_MS else 'NOT met'} in the worst case, "
        f"{'met' if np.median(status) <= GOAL_STATUS_MS else 'NOT met'} at the median)\n"
        f"  first decelerating RPDO1: median {np.nanmedian(decel):.1f} ms, worst "
        f"{np.nanmax(decel):.1f} ms (a cycle is 10 ms)\n"
        f"  longest joint-state gap: {max(out['gap']):.0f} ms; probe started "
        f"{int(sum(out['probe']))} of {args.floods} times\n"
        f"  bus cycles over the run: {missed} missed of {cycles}; lateness p99 since bring-up "
        f"{after.get('lateness_p99_us')} µs"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
