"""The model side of :class:`simulator.twin.ArmTwin`: which arm is plugged, and where it powers up.

On plug and unplug the twin builds the new arm's model (0.1-0.5 s) on a thread of its own
while the dynamics thread goes on integrating the old arm, then installs it between two steps:
the joints that stay keep their position, velocity and demand; new ones take the power-up
pose (the module docstring of :mod:`simulator.twin`). :class:`TwinModel` holds those
methods, as a base class of ``ArmTwin``, which owns the state they read and write. They are
apart from the real-time loop because none of them runs in it or reads the clock: they
build, swap and log, under the same lock.
"""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from common.model.algorithm.clearance import SelfCollisionError, power_up
from common.model.catalogue import Catalogue
from common.model.robot import build_robot
from common.model.sequence import Sequence, format_sequence
from common.model.srdf import collision_matrix
from simulator.dynamics import ArmModel, ArmState, arm_model, with_payload

if TYPE_CHECKING:
    from simulator.chain import SimChain

__all__ = ["TwinModel", "_Prepared"]

log = logging.getLogger("moirs.sim.twin")


@dataclass(frozen=True)
class _Prepared:
    """A model built for a chain, and the pose its joints take (rad), ready to install."""

    sequence: Sequence
    arm: ArmModel | None
    q_rad: np.ndarray


class TwinModel:
    """Build, install and follow the arm's model; :class:`simulator.twin.ArmTwin` sets the
    attributes declared here in its ``__init__``."""

    catalogue: Catalogue
    start_q: tuple[float, ...] | None
    power_ups: list[tuple[str, tuple[float, ...]]]
    payload_kg: float
    chain: SimChain | None
    arm: ArmModel | None
    state: ArmState | None
    sequence: Sequence
    _lock: threading.Lock
    _empty: np.ndarray
    _seg_q0: np.ndarray
    _seg_q1: np.ndarray
    _seg_t0: np.ndarray
    _seg_T: np.ndarray
    _still: int
    _prepared: _Prepared | None
    _builder: threading.Thread | None
    _failed: Sequence | None

    def _rebuild(self, sequence: Sequence) -> None:
        self._install(self._prepare(sequence))

    def _prepare(self, sequence: Sequence) -> _Prepared:
        """The model of ``sequence`` and a pose for it, built off the dynamics thread (a build
        takes 0.1-0.5 s, and an arm in motion must go on moving meanwhile: issue 20's new
        model mid-motion stopped the sim for that long and ended in a following error)."""
        with self._lock:
            old_q = self.state.q.copy() if self.state is not None else self._empty
        if sequence.units:
            robot = build_robot(sequence, catalogue=self.catalogue, geometry=False)
            arm = arm_model(robot, catalogue=self.catalogue)
            if self.payload_kg > 0:
                arm = with_payload(arm, self.payload_kg)
            n = arm.nq
        else:
            arm, n = None, 0
        q = np.zeros(n)
        keep = min(n, len(old_q))
        q[:keep] = old_q[:keep]
        if n > keep:  # a power-up, or modules plugged: where can they physically be?
            pose = self._power_up_pose(sequence, q)
            # plugging a module moves no joint that was there: only the new ones take a pose
            q[keep:] = pose[keep:]
            if keep == 0:
                q = pose
            self.power_ups.append((format_sequence(sequence), tuple(float(v) for v in q)))
        return _Prepared(sequence, arm, q)

    def _install(self, prepared: _Prepared) -> None:
        """Swap in a prepared model; the joints that stay keep their position, velocity and
        demand as they are now (not as they were when the build began)."""
        sequence, arm, q = prepared.sequence, prepared.arm, prepared.q_rad.copy()
        n = len(q)
        with self._lock:
            old = self.state
            keep = min(n, len(old.q)) if old is not None else 0
            state = ArmState.at_rest(arm, q) if arm is not None else None
            seg_q0, seg_q1 = q.copy(), q.copy()
            seg_t0, seg_T = np.zeros(n), np.ones(n)
            if state is not None and old is not None and keep:
                state.q[:keep], state.v[:keep], state.t_s = old.q[:keep], old.v[:keep], old.t_s
                seg_q0[:keep], seg_q1[:keep] = self._seg_q0[:keep], self._seg_q1[:keep]
                seg_t0[:keep], seg_T[:keep] = self._seg_t0[:keep], self._seg_T[:keep]
            self.arm, self.state, self.sequence = arm, state, sequence
            self._seg_q0, self._seg_q1, self._seg_t0, self._seg_T = seg_q0, seg_q1, seg_t0, seg_T
            self._still = 0
        log.info("twin: arm %s with %d joint(s)", format_sequence(sequence) or "(empty)", n)

    def _follow_chain(self) -> None:
        """On the dynamics thread: install a model built for the chain, or start building one
        when the chain changed (one build at a time; a failed one is not tried again)."""
        assert self.chain is not None
        prepared, self._prepared = self._prepared, None
        if prepared is not None:
            self._install(prepared)
        sequence = self.chain.sequence
        if sequence == self.sequence or sequence == self._failed:
            return
        if self._builder is not None and self._builder.is_alive():
            return

        def build() -> None:
            try:
                self._prepared = self._prepare(sequence)
            except Exception:  # a bug in the model: keep simulating the old arm, say why
                log.exception("twin: cannot build %s", format_sequence(sequence))
                self._failed = sequence

        self._builder = threading.Thread(target=build, daemon=True, name="sim-rebuild")
        self._builder.start()

    def _power_up_pose(self, sequence: Sequence, q: np.ndarray) -> np.ndarray:
        if self.start_q is not None:
            start, self.start_q = np.asarray(self.start_q, dtype=float), None
            if start.shape != q.shape:
                raise ValueError(
                    f"start pose {list(start)} has {start.size} joint(s): expected "
                    f"{q.size} for {format_sequence(sequence)}"
                )
            return start
        robot = build_robot(sequence, catalogue=self.catalogue)
        try:
            pose = power_up(robot, collision_matrix(robot), near=q)
        except SelfCollisionError as exc:
            log.warning("twin: %s; powering up at %s anyway", exc, np.round(q, 4).tolist())
            return q
        if pose.rest is not None:
            log.info("twin: %s", pose.message())
        return np.asarray(pose.q_rad, dtype=float)
