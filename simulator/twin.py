"""The digital twin behind a simulated chain: the arm's dynamics in real time, one drive per module.

:class:`ArmTwin` integrates the whole arm (:mod:`simulator.dynamics`) at 1 kHz, locked to the
monotonic clock, from the model of what is physically plugged on the :class:`SimChain`
(rebuilt on plug and unplug, off the dynamics thread, which goes on integrating the old arm
meanwhile; the joints that stay keep their position, velocity and demand). Each module that gets a
node id gets a :class:`simulator.drive402.Drive402` on the joint with that number (the
actuator address is the joint number, design.md §4)::

    twin = ArmTwin()
    chain = SimChain(bus, "H1-L3(pivot=90,port=45)-L1", drive_factory=twin.drive_factory)
    twin.bind(chain)
    with chain, twin:
        ...

A joint whose drive is not in *Operation enabled* holds its position like a brake would, with
at most the actuator's peak torque: an arm too heavy for its modules sags even at rest.

**Power-up pose.** The arm powers up where such an arm can physically be: q = 0 if that is
clear of itself (by the padding), else the rest pose of
:func:`common.model.algorithm.clearance.power_up` (the pose modelgen reports in ``model/info``).
``start_q`` overrides it (``moirs sim --start``). A module plugged later comes up at its own
zero beside the joints that stay; if that pose is not clear, the nearest clear pose to it is
taken instead.

**Time as a drive keeps it.** A drive's interpolator runs on real time, however busy the
computer that simulates it. So the twin's clock follows the wall clock: a dynamics thread that
woke late integrates the time it missed in longer steps (up to 3 ms, 100 per wake) instead of
dropping it; each SYNC starts its demand segment at its time on the wire (the sender's
stamp of the CAN sample, made as it was put), not when this process got to it; and while
SYNCs come, the twin integrates no further than the next SYNC's time, so a SYNC taken late
still applies where it belongs. Before, a starved twin started each segment at its lagging
clock, cut the one before it short, and its demand raced the setpoints (up to 2.4x the
velocity limit measured in the chaos run; ``tests/can/test_sim_dynamics.py`` replays such a
starvation).

**An arm at rest costs nothing.** Once the arm has not moved (position change under 1e-12 rad,
speed under 1e-9 rad/s per step) for :data:`_STILL_STEPS` steps while its demand is constant,
it is at its fixed point: the integration is skipped (time still advances) and the thread
wakes every 10 ms, until a demand that moves, a hold or a rebuild. The state then differs from
an integrated one by less than 1e-9 rad, a thousandth of the drives' µrad resolution.

**Few wakes.** A moving arm is still integrated in 1 ms steps, but the thread wakes every
5 ms and integrates the steps due at once: what a drive reports is read at a SYNC, and a SYNC
first integrates the twin up to its own time (:meth:`ArmTwin._command`), so nothing on the
wire sees when the thread woke. At the next SYNC's time the thread does not poll for it, for
the same reason. Waking at 1 kHz, and every 0.5 ms while waiting for a SYNC, cost more than
the integration itself (issue 22: ``bench/bench_cpu.py``).
"""

from __future__ import annotations

import logging
import threading
import time
from typing import TYPE_CHECKING

import canopen
import numpy as np

from common.fabric.closing import Closing
from common.model.catalogue import Catalogue, default_catalogue
from common.model.sequence import Sequence
from simulator.drive402 import Drive402
from simulator.dynamics import DT_S, ArmModel, ArmState, step
from simulator.twin_model import TwinModel, _Prepared

if TYPE_CHECKING:
    from simulator.chain import SimChain

__all__ = ["ArmTwin"]

log = logging.getLogger("moirs.sim.twin")

#: a late thread integrates what it missed in at most this many steps per wake, each up to
#: :data:`_MAX_STEP_S` long; later than that (300 ms), it drops the rest of the time
_MAX_CATCH_UP_STEPS = 100
#: the longest catch-up step: omega h <= 0.3 for the stiffest servo (omega <= 100 rad/s,
#: simulator.dynamics.closed_loop), well inside symplectic Euler's stability
_MAX_STEP_S = 0.003
#: while SYNCs come, the twin runs at most this many SYNC periods past the latest (up to the
#: next one's time: a drive knows nothing new before it), and waits
#: at most :data:`_SYNC_WAIT_S` for the next before it runs on without (the drives hold)
_SYNC_HORIZON = 1.0
_SYNC_WAIT_S = 0.25
_SEQUENCE_CHECK_STEPS = 50
_STILL_STEPS = 200  # steps without motion before the arm counts as at rest
_STILL_DQ_RAD = 1e-12
_STILL_V_RAD_S = 1e-9
_WAKE_STEPS = 5  # moving: wake every 5 steps and integrate them at once
_STILL_WAKE_STEPS = 10  # at rest: every 10 steps


class _TwinAxis:
    """Joint ``index`` of the twin, as a :class:`simulator.drive402.Axis`."""

    def __init__(self, twin: ArmTwin, index: int) -> None:
        self._twin = twin
        self.index = index

    def command(self, q_rad: float, period_s: float, at_s: float | None = None) -> None:
        self._twin._command(self.index, q_rad, period_s, at_s)

    def hold(self) -> None:
        self._twin._hold(self.index)

    def demand_rad(self) -> float:
        return self._twin._demand(self.index)

    def actual(self) -> tuple[float, float, float]:
        return self._twin._actual(self.index)


class ArmTwin(TwinModel, Closing):
    """Real-time arm dynamics for a :class:`SimChain` (see the module docstring); the model it
    follows (build, install, power-up pose) is :class:`simulator.twin_model.TwinModel`."""

    def __init__(
        self,
        *,
        catalogue: Catalogue | None = None,
        payload_kg: float = 0.0,
        dt_s: float = DT_S,
        start_q: tuple[float, ...] | None = None,
    ) -> None:
        self.catalogue = catalogue or default_catalogue()
        #: the power-up pose asked for (rad), instead of the physical one; used once
        self.start_q = start_q
        #: the pose of each power-up and plug, rad: (sequence, q), the newest last
        self.power_ups: list[tuple[str, tuple[float, ...]]] = []
        self.payload_kg = payload_kg
        self.dt_s = dt_s
        self.chain: SimChain | None = None
        self.arm: ArmModel | None = None
        self.state: ArmState | None = None
        self.sequence = Sequence(())
        #: steps integrated, steps dropped because the thread fell behind, busy time (s)
        self.steps = self.dropped_steps = 0
        self.busy_s = 0.0
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._clock_s = 0.0  # twin time of the state (s)
        self._clock_ns = time.perf_counter_ns()  # the wall clock's instant of _clock_s
        #: twin time of the latest SYNC taken, and the SYNC period (s)
        self._sync_s = -1.0
        self._sync_period_s = 0.0
        self._empty = np.zeros(0)
        # CSP demand per joint: from seg_q0 at seg_t0 to seg_q1 over seg_T (linear)
        self._seg_q0 = self._seg_q1 = self._seg_t0 = self._seg_T = self._empty
        self._still = 0  # steps in a row without motion under a constant demand
        self._settled_s = 0.0  # twin time when every demand segment has ended
        #: steps skipped because the arm was at rest
        self.skipped_steps = 0
        self._prepared: _Prepared | None = None  # built by the builder, installed by _run
        self._builder: threading.Thread | None = None
        self._failed: Sequence | None = None  # a sequence whose model could not be built

    # -- wiring -------------------------------------------------------------------------------
    def bind(self, chain: SimChain) -> None:
        """Follow ``chain``'s physical sequence (call before the chain starts)."""
        self._rebuild(chain.sequence)
        self.chain = chain  # after: the dynamics thread follows the chain from here on

    def drive_factory(self, node: canopen.LocalNode) -> Drive402:
        """A drive on joint ``node.id`` (give this to :class:`SimChain` as ``drive_factory``)."""
        return Drive402(node, _TwinAxis(self, int(node.id or 1) - 1))

    # -- lifetime -----------------------------------------------------------------------------
    def start(self) -> ArmTwin:
        if self._thread is None:
            self._stop.clear()
            self._thread = threading.Thread(target=self._run, daemon=True, name="sim-dynamics")
            self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None

    def __enter__(self) -> ArmTwin:
        return self.start()

    # -- the axes (called from the CAN receive thread) ---------------------------------------
    def _now_s(self) -> float:
        """With the lock held: this instant in twin time, the state's time plus the wall time
        since. A drive's interpolator runs on real time however late the integration is: a
        segment that started at the lagging twin clock would cut the one before it short,
        and a starved twin's demand raced the joint (the chaos run: 2.4x its velocity limit)."""
        return self._clock_s + max(0, time.perf_counter_ns() - self._clock_ns) / 1e9

    def _demand_now(self, i: int, t_s: float | None = None) -> float:
        t = self._clock_s if t_s is None else t_s
        frac = min(1.0, max(0.0, (t - self._seg_t0[i]) / self._seg_T[i]))
        return float(self._seg_q0[i] + (self._seg_q1[i] - self._seg_q0[i]) * frac)

    def _twin_time_of(self, at_s: float | None) -> float:
        """With the lock held: the twin time of the UNIX time ``at_s`` (None: now), at most
        now (clocks of two processes may disagree by microseconds)."""
        now = self._now_s()
        if at_s is None:
            return now
        at_ns = round(at_s * 1e9) - (time.time_ns() - time.perf_counter_ns())
        return min(now, self._clock_s + (at_ns - self._clock_ns) / 1e9)

    def _command(self, i: int, q_rad: float, period_s: float, at_s: float | None = None) -> None:
        with self._lock:
            if i < len(self._seg_q0):
                # at the SYNC's time on the wire, however late this process took it; never
                # before the segment it follows (SYNCs in order)
                now = max(self._twin_time_of(at_s), float(self._seg_t0[i]))
                # A backlog of SYNCs (this process starved, then taking them at once): the
                # twin first moves up to this one's time under the segment before it. With one
                # segment per joint, the last of the backlog would otherwise replace the rest,
                # a step of several cycles in the servo's reference (3 rad/s on an L joint).
                at_ns = self._clock_ns + round((now - self._clock_s) * 1e9)
                self._integrate_locked(at_ns, _MAX_CATCH_UP_STEPS)
                self._sync_s = max(self._sync_s, now)
                self._sync_period_s = period_s
                q0 = self._demand_now(i, now)
                if q0 == q_rad == self._seg_q1[i]:
                    return  # the same constant demand (a hold in CSP): nothing changes
                self._seg_q0[i] = q0
                self._seg_q1[i] = q_rad
                self._seg_t0[i] = now
                self._seg_T[i] = period_s
                self._still = 0
                self._settled_s = max(self._settled_s, now + period_s)

    def _hold(self, i: int) -> None:
        with self._lock:
            if self.state is not None and i < len(self._seg_q0):
                self._seg_q0[i] = self._seg_q1[i] = self.state.q[i]
                self._still = 0

    def _demand(self, i: int) -> float:
        with self._lock:
            return self._demand_now(i) if i < len(self._seg_q0) else 0.0

    def _actual(self, i: int) -> tuple[float, float, float]:
        state = self.state
        if state is None or i >= len(state.q):
            return 0.0, 0.0, 0.0
        return float(state.q[i]), float(state.v[i]), float(state.tau[i])

    # -- the real-time loop -------------------------------------------------------------------
    def _step_once(self, dt_s: float | None = None) -> None:
        with self._lock:
            self._step_locked(self.dt_s if dt_s is None else dt_s)

    def _step_locked(self, dt_s: float) -> None:
        self._clock_s += dt_s
        self._clock_ns += round(dt_s * 1e9)
        arm, state = self.arm, self.state
        if arm is None or state is None:
            return
        if self._still >= _STILL_STEPS and self._clock_s >= self._settled_s:
            state.t_s += dt_s  # at its fixed point: integrating would change nothing
            self.skipped_steps += 1
            return
        frac = np.clip((self._clock_s - self._seg_t0) / self._seg_T, 0.0, 1.0)
        delta = self._seg_q1 - self._seg_q0
        q_ref = self._seg_q0 + delta * frac
        v_ref = np.where(frac < 1.0, delta / self._seg_T, 0.0)
        q_before = state.q.copy()
        step(arm, state, q_ref, v_ref, dt_s)
        still = (
            float(np.abs(state.q - q_before).max(initial=0.0)) < _STILL_DQ_RAD
            and float(np.abs(state.v).max(initial=0.0)) < _STILL_V_RAD_S
            and self._clock_s >= self._settled_s
        )
        self._still = self._still + 1 if still else 0

    def _integrate_locked(self, until_ns: int, max_steps: int) -> int:
        """With the lock held: integrate from the state's time up to ``until_ns`` (the wall
        clock, perf ns): 1 ms steps when on time, longer ones (up to :data:`_MAX_STEP_S`) when
        late, at most ``max_steps``. The number of steps."""
        dt_ns = round(self.dt_s * 1e9)
        due_ns = until_ns - self._clock_ns
        if due_ns < dt_ns:
            return 0
        n = min(due_ns // dt_ns, max_steps)
        h_s = min(due_ns // n, round(_MAX_STEP_S * 1e9)) / 1e9
        for _ in range(n):
            self._step_locked(h_s)
        self.steps += n
        return n

    def _advance(self, now_ns: int) -> int:
        """Integrate the wall time up to ``now_ns`` not integrated yet: in 1 ms steps when on
        time; when late, in at most :data:`_MAX_CATCH_UP_STEPS` longer ones (up to
        :data:`_MAX_STEP_S`), so the twin keeps the wall clock's time instead of dropping it
        (a twin that dropped time lagged its setpoints for good); beyond that, the rest is
        dropped and counted."""
        dt_ns = round(self.dt_s * 1e9)
        steps_before = self.steps
        with self._lock:
            until_ns = now_ns
            # While SYNCs come, not past the next one's time: a SYNC this process takes late
            # (its thread starved) then applies where it belongs, not as a step in the servo's
            # reference after the twin ran on without it. Without SYNCs, the drives hold.
            next_sync_s = self._sync_s + _SYNC_HORIZON * self._sync_period_s
            since_sync_s = self._clock_s + (now_ns - self._clock_ns) / 1e9 - self._sync_s
            if self._sync_s >= 0 and since_sync_s < _SYNC_WAIT_S:
                until_ns = min(now_ns, self._clock_ns + round((next_sync_s - self._clock_s) * 1e9))
            n = self._integrate_locked(until_ns, _MAX_CATCH_UP_STEPS)
            late_ns = now_ns - self._clock_ns
            if until_ns == now_ns and late_ns >= dt_ns:  # not a wait for the next SYNC
                self.dropped_steps += late_ns // dt_ns
                self._clock_ns = now_ns - late_ns % dt_ns
        if self.chain is not None and (self.steps // _SEQUENCE_CHECK_STEPS) > (
            steps_before // _SEQUENCE_CHECK_STEPS
        ):
            self._follow_chain()
        return n

    def _run(self) -> None:
        dt_ns = round(self.dt_s * 1e9)
        with self._lock:
            self._clock_ns = time.perf_counter_ns()
        while not self._stop.is_set():
            now = time.perf_counter_ns()
            self._advance(now)
            self.busy_s += (time.perf_counter_ns() - now) / 1e9
            wake_ns = (_STILL_WAKE_STEPS if self._still >= _STILL_STEPS else _WAKE_STEPS) * dt_ns
            # From the twin's clock: caught up, the next wake integrates wake_ns; held at the
            # next SYNC's time, the SYNC integrates itself and this wake only looks again.
            delay_ns = max(self._clock_ns + wake_ns, now + dt_ns) - time.perf_counter_ns()
            if delay_ns > 0:
                time.sleep(delay_ns / 1e9)
