"""Inverse kinematics of a frame of a pinocchio model: damped Gauss-Newton, compiled, many seeds.

A goal is a position of the frame (3 equations: any arm, the only choice below 6 DoF) or a
full pose (6 equations: 6 DoF or more). The solver runs attempts in order: the first from
``q_seed``, the rest from configurations drawn from ``numpy.random.default_rng(seed)``, so
the same call always gives the same answer, and the first solution is usually the one
nearest the seed.

One attempt is a damped Gauss-Newton descent on the world-frame error (position, and the
rotation vector ``log3(R_goal R^T)``): ``dq = J^T (J J^T + lambda I)^-1 e`` with the
damping ``lambda`` tied to the error, so it is Newton near the goal and a short step far
from it. Revolute joint angles are wrapped into (-pi, pi] and clamped to the limits after
every step. An attempt ends when it converges (it counts only within the limits), when it
stops making progress, or after ``max_iterations``. Measured on 6-DoF arms of this project
(``bench/bench_ik.py``), a plain descent from a random start converges in about 40 % of the
attempts, mostly within 20 iterations, and stalls in a local minimum or against a limit
otherwise; so a short attempt and many restarts beat a long, careful one.

The inner loop is compiled with numba (the chain's FK, Jacobian, the error and a Cholesky
solve, all in one function): an iteration costs well under a microsecond, where the same
step through pinocchio's Python bindings costs 15-20 us. The chain is read from the
pinocchio model once (:func:`ik_chain`, cached per model): the joints that support the
frame, each a 1-DoF revolute or prismatic joint with its placement and axis.

Unreachable goals: a position farther from the first joint than the chain can reach is
refused at once; otherwise the solver gives up after ``max_attempts``, returning the best
configuration it saw and its distances to the goal (milliseconds, never seconds).
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike, NDArray

from common.model.algorithm.ik_loop import attempts

__all__ = ["IKChain", "IKResult", "PoseGoal", "ik_chain", "solve_ik"]

_Array = NDArray[np.float64]

#: joint kinds of the compiled chain (:mod:`common.model.algorithm.ik_loop`)
_REVOLUTE, _PRISMATIC = 0, 1
_AXES = {"X": (1.0, 0.0, 0.0), "Y": (0.0, 1.0, 0.0), "Z": (0.0, 0.0, 1.0)}


@dataclass(frozen=True)
class PoseGoal:
    """Frame position (m, base frame) and, optionally, orientation (``oMframe`` rotation)."""

    position_m: _Array
    rotation: _Array | None = None


@dataclass(frozen=True)
class IKResult:
    """What :func:`solve_ik` found.

    ``q`` is the solution when ``success``, else the best configuration seen (smallest error
    relative to the tolerances). ``position_error_m`` / ``orientation_error_rad`` are its
    distances to the goal (the orientation error is 0 for a position goal).
    ``iterations`` counts descent steps over all ``attempts``. ``rejected`` are the
    converged solutions that ``collision_check`` rejected, in the order found.
    """

    success: bool
    q: _Array
    position_error_m: float
    orientation_error_rad: float
    iterations: int
    attempts: int
    rejected: tuple[_Array, ...] = ()


@dataclass(frozen=True)
class IKChain:
    """The joints that move one frame, as flat arrays for the compiled loop.

    Per chain joint k (root first): ``idx_q[k]`` its index in q, ``rotation[k]`` and
    ``translation[k]`` its placement in its parent, ``axis[k]`` its unit axis in its own
    frame, ``kind[k]`` revolute (0) or prismatic (1). ``frame_rotation`` and
    ``frame_translation`` place the frame in the last joint. ``reach_m`` bounds the distance
    from the first joint's origin to the frame (prismatic travel included).
    """

    nq: int
    idx_q: NDArray[np.int64]
    rotation: _Array
    translation: _Array
    axis: _Array
    kind: NDArray[np.int64]
    frame_rotation: _Array
    frame_translation: _Array
    reach_m: float
    lower: _Array
    upper: _Array

    @property
    def arrays(
        self,
    ) -> tuple[NDArray[np.int64], _Array, _Array, _Array, NDArray[np.int64], _Array, _Array]:
        """The compiled loop's view: (idx_q, rotation, translation, axis, kind, frame_rotation,
        frame_translation)."""
        return (self.idx_q, self.rotation, self.translation, self.axis, self.kind,
                self.frame_rotation, self.frame_translation)  # fmt: skip


def _joint_axis(joint: pin.JointModel) -> tuple[int, tuple[float, float, float]]:
    name = joint.shortname()
    for prefix, kind in (("JointModelR", _REVOLUTE), ("JointModelP", _PRISMATIC)):
        if name.startswith(prefix):
            rest = name[len(prefix) :]
            if rest in _AXES:
                return kind, _AXES[rest]
            if rest in ("evoluteUnaligned", "rismaticUnaligned"):
                axis = np.asarray(joint.extract().axis, dtype=float)
                return kind, tuple(float(v) for v in axis / np.linalg.norm(axis))  # type: ignore[return-value]
    raise ValueError(
        f"IK supports 1-DoF revolute and prismatic joints, got {name} (joint {joint.id})"
    )


_CHAINS: dict[tuple[int, int], tuple[pin.Model, IKChain]] = {}
_CHAINS_LOCK = threading.Lock()


def ik_chain(model: pin.Model, frame: str | int = "tool") -> IKChain:
    """The compiled-loop view of the joints that move ``frame`` (a name or frame id).

    Cached per (model object, frame): building it reads the model once.
    """
    frame_id = model.getFrameId(frame) if isinstance(frame, str) else int(frame)
    if frame_id >= model.nframes:
        raise ValueError(f"model has no frame {frame!r}")
    key = (id(model), frame_id)
    with _CHAINS_LOCK:
        hit = _CHAINS.get(key)
        if hit is not None and hit[0] is model:
            return hit[1]
    f = model.frames[frame_id]
    joints = [int(j) for j in model.supports[f.parentJoint] if j > 0]
    kinds, axes = [], []
    for j in joints:
        kind, axis = _joint_axis(model.joints[j])
        kinds.append(kind)
        axes.append(axis)
    placements = [model.jointPlacements[j] for j in joints]
    lower = np.array(model.lowerPositionLimit, dtype=float)
    upper = np.array(model.upperPositionLimit, dtype=float)
    idx_q = np.array([model.joints[j].idx_q for j in joints], dtype=np.int64)
    reach = float(sum(np.linalg.norm(p.translation) for p in placements[1:]))
    reach += float(np.linalg.norm(f.placement.translation))
    for k, kind in enumerate(kinds):
        if kind == _PRISMATIC:
            i = idx_q[k]
            reach += max(abs(lower[i]), abs(upper[i])) if np.isfinite(lower[i] + upper[i]) else 1e9
    chain = IKChain(
        nq=int(model.nq),
        idx_q=idx_q,
        rotation=np.array([p.rotation for p in placements]).reshape(-1, 3, 3),
        translation=np.array([p.translation for p in placements]).reshape(-1, 3),
        axis=np.array(axes, dtype=float).reshape(-1, 3),
        kind=np.array(kinds, dtype=np.int64),
        frame_rotation=np.array(f.placement.rotation),
        frame_translation=np.array(f.placement.translation),
        reach_m=reach,
        lower=lower,
        upper=upper,
    )
    with _CHAINS_LOCK:
        if len(_CHAINS) > 32:
            _CHAINS.clear()
        _CHAINS[key] = (model, chain)
    return chain


# -- the public call ------------------------------------------------------------------------
def solve_ik(
    model: pin.Model,
    target: PoseGoal,
    *,
    q_seed: ArrayLike,
    seed: int = 0,
    frame: str | int = "tool",
    tol_m: float = 1e-4,
    tol_rad: float = 1e-3,
    joint_limits: tuple[ArrayLike, ArrayLike] | None = None,
    collision_check: Callable[[_Array], bool] | None = None,
    max_attempts: int = 300,
    max_iterations: int = 40,
    damping: float = 0.01,
) -> IKResult:
    """A configuration that puts ``frame`` at ``target``, within ``tol_m`` and ``tol_rad``.

    ``joint_limits`` (lower, upper; rad or m, length nq) default to the model's position
    limits. ``collision_check(q) -> bool`` (True = free), when given, rejects converged
    solutions and the search goes on. ``q_seed`` is the first attempt's start, and gives
    the joints that do not move the frame their values. Deterministic for a seed.
    A pose goal needs at least 6 chain joints (``ValueError`` otherwise).
    """
    chain = ik_chain(model, frame)
    q0 = np.asarray(q_seed, dtype=float).reshape(-1)
    if q0.shape != (chain.nq,) or not np.all(np.isfinite(q0)):
        raise ValueError(f"q_seed must be {chain.nq} finite values, got {q0.tolist()}")
    pose = target.rotation is not None
    if pose and chain.idx_q.size < 6:
        raise ValueError(
            f"a pose goal needs 6 or more joints moving the frame; this one has "
            f"{chain.idx_q.size}: give a position goal"
        )
    lower, upper = (
        (chain.lower, chain.upper)
        if joint_limits is None
        else (np.asarray(joint_limits[0], float), np.asarray(joint_limits[1], float))
    )
    goal_pos = np.asarray(target.position_m, dtype=float).reshape(3)
    goal_rot = np.asarray(target.rotation, dtype=float).reshape(3, 3) if pose else np.eye(3)
    best_q = np.clip(q0, lower, upper)
    best = np.array([np.inf, np.inf, np.inf])
    # Out of reach: no configuration can bring the frame there; say how far, at once.
    first = np.array(chain.translation[0]) if chain.idx_q.size else np.zeros(3)
    gap = float(np.linalg.norm(goal_pos - first)) - chain.reach_m
    if gap > tol_m:
        return IKResult(False, best_q, gap, math.nan if pose else 0.0, 0, 0)
    rng = np.random.default_rng(seed)
    seeds = rng.uniform(
        np.where(np.isfinite(lower), lower, -math.pi),
        np.where(np.isfinite(upper), upper, math.pi),
        (max_attempts, chain.nq),
    )
    seeds[0] = best_q
    arrays = chain.arrays
    iterations, done, rejected = 0, 0, list[_Array]()
    while done < max_attempts:
        found, its = attempts(
            seeds[done:], arrays, goal_rot, goal_pos, pose, lower, upper, tol_m, tol_rad,
            max_iterations, damping, best_q, best,
        )  # fmt: skip
        iterations += its
        if found < 0:
            done = max_attempts
            break
        done += found + 1
        q = best_q.copy()
        if collision_check is None or collision_check(q):
            return IKResult(
                True, q, float(best[1]), float(best[2]), iterations, done, tuple(rejected)
            )
        rejected.append(q)
        best[:] = np.inf  # a rejected solution is not the best answer: keep looking
    if rejected and not np.isfinite(best[0]):
        best_q, best[1], best[2] = rejected[0], 0.0, 0.0
    result = (float(best[1]), float(best[2]), iterations, done, tuple(rejected))
    return IKResult(False, best_q.copy(), *result)
