"""One candidate arm against the task: reach, collision, torque, and the timed tour.

:func:`evaluate` answers, for each target, whether the arm reaches it and, if not, why and
by how much: *out of reach* (mm short, from the reach band or the IK's closest approach),
*in collision* (every joint solution hits the scene or the arm itself; the pairs named), or
*over torque* (every collision-free solution needs more than a joint's nominal holding
torque at the payload, by so many N m). The home pose (all joints 0, where the simulated arm
powers up) must be collision-free too. Everything is deterministic: the IK seeds derive from
the task's seed and the sequence string, never from the order of evaluation.

:func:`tour` plans and times the tour home -> target 1 -> ... -> target n with the planner
(:func:`services.planner.planning.plan_path`, :func:`services.planner.timing.time_path`),
resting at every target, through the joint solutions :func:`evaluate` chose.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin
from numpy.typing import NDArray

from common.fabric.exceptions import PlanningError
from common.fabric.messages import Scene
from common.model.algorithm.ik import PoseGoal
from common.model.catalogue import Catalogue, default_catalogue
from common.model.limits import ACCELERATION_TIME_S, JERK_TIME_S
from common.model.sequence import Sequence, format_sequence, model_id, parse_sequence
from common.model.urdf import sequence_to_urdf
from design.enumerate import module_count, sequence_mass_kg
from design.reach import reach_bounds
from services.planner.collision import CollisionChecker, CollisionOptions
from services.planner.model import PlanningModel, load_model
from services.planner.planning import plan_path
from services.planner.timing import payload_model, time_path

__all__ = [
    "Evaluation",
    "Target",
    "TargetResult",
    "Task",
    "TourResult",
    "candidate_seed",
    "evaluate",
    "solve_target",
    "tour",
    "warm_up",
]

_Array = NDArray[np.float64]
#: IK attempts of the kinematic screen (no scene): a miss costs about 1 ms per target
SCREEN_ATTEMPTS = 32
#: OMPL's time limit per tour leg, s (the roadmap and the straight line come first)
LEG_TIMEOUT_S = 2.0


@dataclass(frozen=True)
class Target:
    """A tool position (m, base frame) and, for 6-DoF arms, optionally a tool rotation."""

    name: str
    position_m: _Array
    rotation: _Array | None = None


@dataclass(frozen=True)
class Task:
    """The scene, the targets in tour order, the payload (kg), the seed and the paddings."""

    scene: Scene
    targets: tuple[Target, ...]
    payload_kg: float = 0.0
    seed: int = 0
    collision: CollisionOptions = field(default_factory=CollisionOptions)
    catalogue: Catalogue = field(default_factory=default_catalogue)

    @property
    def position_only(self) -> bool:
        return all(t.rotation is None for t in self.targets)


@dataclass(frozen=True)
class TargetResult:
    """``reason`` is None (reached), ``out of reach``, ``in collision``, ``over torque``
    or ``not checked`` (a search stops at the first miss); ``by`` is in ``by_unit``."""

    name: str
    reason: str | None
    by: float = 0.0
    by_unit: str = ""
    detail: str = ""
    q_rad: tuple[float, ...] | None = None

    @property
    def reached(self) -> bool:
        return self.reason is None


@dataclass(frozen=True)
class Evaluation:
    sequence: str
    modules: int
    mass_kg: float
    targets: tuple[TargetResult, ...]
    home_ok: bool = True
    home_detail: str = ""
    duration_lb_s: float = 0.0

    @property
    def feasible(self) -> bool:
        return self.home_ok and all(t.reached for t in self.targets)

    @property
    def reached(self) -> int:
        return sum(t.reached for t in self.targets)

    @property
    def in_reach(self) -> int:
        """Targets reached, or not ruled out (``not checked``): a search's measure of promise."""
        return sum(t.reason in (None, "not checked") for t in self.targets)

    @property
    def miss_m(self) -> float:
        """Sum of the distances by which targets are out of reach (m); others count 0."""
        return sum(t.by / 1000 for t in self.targets if t.reason == "out of reach")


@dataclass(frozen=True)
class TourResult:
    duration_s: float | None  # None: no collision-free, torque-feasible tour
    legs_s: tuple[float, ...] = ()
    detail: str = ""


def candidate_seed(sequence: Sequence | str, seed: int) -> int:
    """The IK and planner seed of one candidate: a function of the task seed and the arm."""
    text = sequence if isinstance(sequence, str) else format_sequence(sequence)
    digest = int(hashlib.sha256(f"{seed}:{text}".encode()).hexdigest()[:8], 16)
    return digest & 0x3FFFFFFF


def solve_target(
    pm: PlanningModel, checker: CollisionChecker, target: Target, q_start: _Array, seed: int
) -> _Array:
    """The one call of a full, collision-aware IK (:func:`common.model.algorithm.ik.solve_ik`, the
    planner's solver, with the planner's collision check); raises PlanningError
    ``goal_in_collision`` or ``unreachable`` as the planner would."""
    from common.model.algorithm.ik import solve_ik

    goal = PoseGoal(target.position_m, target.rotation)
    lo, hi = pm.limits.lower_rad, pm.limits.upper_rad
    result = solve_ik(
        pm.model,
        goal,
        q_seed=np.clip(q_start, lo, hi),
        seed=seed,
        joint_limits=(lo, hi),
        collision_check=checker.is_valid,
    )
    if result.success:
        return np.asarray(result.q, dtype=float)
    if result.rejected:
        contacts = "; ".join(checker.contacts(result.rejected[0])[:3])
        raise PlanningError(
            "goal_in_collision", f"every IK solution found is in collision: {contacts}"
        )
    raise PlanningError(
        "unreachable", f"closest tool position found {result.position_error_m * 1000:.1f} mm away"
    )


def _screen(
    model: pin.Model, target: Target, q_start: _Array, seed: int
) -> tuple[_Array | None, float]:
    """Kinematics only (no scene): a solution, or None and the closest approach (m)."""
    from common.model.algorithm.ik import solve_ik

    goal = PoseGoal(target.position_m, target.rotation)
    result = solve_ik(model, goal, q_seed=q_start, seed=seed, max_attempts=SCREEN_ATTEMPTS)
    return (result.q if result.success else None), float(result.position_error_m)


def warm_up(task: Task) -> None:
    """Run the IK once (numba loads or compiles it), so that forked workers inherit it."""
    from common.model.sequence import Unit

    cat = task.catalogue
    unit = Unit(next(iter(cat.actuators)), min(cat.unit_types))
    model = pin.buildModelFromXML(sequence_to_urdf(Sequence((unit,)), catalogue=cat))
    _screen(model, Target("warm-up", np.zeros(3)), np.zeros(model.nq), 0)


def _canonical(sequence: Sequence, task: Task) -> str:
    """The sequence with what the task cannot see taken out (the last port, for position
    targets), so that twins get the same seeds and so the same answers."""
    units = sequence.units
    if task.position_only and units and units[-1].port_deg != 0:
        last = units[-1]
        units = (*units[:-1], type(last)(last.kind, last.k, last.pivot_deg, 0.0))
    return format_sequence(Sequence(units))


def _planning_model(sequence: Sequence, cat: Catalogue) -> PlanningModel:
    return load_model(sequence_to_urdf(sequence, catalogue=cat), model_id(sequence))


def _leg_lower_bound_s(pm: PlanningModel, a: _Array, b: _Array) -> float:
    """No path between a and b is faster, rest to rest, than the slowest joint's own move."""
    dq = np.abs(b - a)
    v = pm.limits.velocity_rad_s
    acc = v / ACCELERATION_TIME_S
    jerk = acc / JERK_TIME_S
    t = np.maximum.reduce([dq / v, 2 * np.sqrt(dq / acc), np.cbrt(32 * dq / jerk)])
    return float(t.max()) if t.size else 0.0


def _over_torque(model: pin.Model, data: pin.Data, q: _Array, nominal: _Array) -> float:
    """By how much the worst joint's holding torque at q exceeds its nominal torque, N m."""
    tau = np.abs(pin.computeGeneralizedGravity(model, data, q))
    return float(np.max(tau - nominal))


def evaluate(sequence: Sequence, task: Task, *, fail_fast: bool = False) -> Evaluation:
    """Reach, collision and torque at every target, and the home pose (see the module doc).

    With ``fail_fast`` the first miss ends it (the rest are ``not checked``): what a search
    needs once some arm is feasible.
    """
    cat = task.catalogue
    seed = candidate_seed(_canonical(sequence, task), task.seed)
    results: list[TargetResult | None] = [None] * len(task.targets)
    home_detail, lower_bound = "", 0.0

    def done() -> Evaluation:
        return Evaluation(
            sequence=format_sequence(sequence),
            modules=module_count(sequence, cat),
            mass_kg=sequence_mass_kg(sequence, cat),
            targets=tuple(
                r or TargetResult(t.name, "not checked")
                for r, t in zip(results, task.targets, strict=True)
            ),
            home_ok=not home_detail,
            home_detail=home_detail,
            duration_lb_s=lower_bound,
        )

    urdf = sequence_to_urdf(sequence, catalogue=cat)
    model = pin.buildModelFromXML(urdf)
    tool = int(model.getFrameId("tool"))
    band = reach_bounds(model, tool)
    for i, t in enumerate(task.targets):
        if t.rotation is not None and model.nq < 6:
            results[i] = TargetResult(
                t.name,
                "out of reach",
                0.0,
                "mm",
                f"a pose target needs 6 joints, the arm has {model.nq}",
            )
        elif (miss := band.miss_m(t.position_m)) > 0:
            results[i] = TargetResult(
                t.name,
                "out of reach",
                miss * 1000,
                "mm",
                "outside the reach band of the link lengths",
            )
    screened: dict[int, _Array] = {}
    for i, t in enumerate(task.targets):
        if results[i] is not None:
            continue
        q0, err = _screen(model, t, np.zeros(model.nq), seed + i)
        if q0 is None:
            results[i] = TargetResult(
                t.name, "out of reach", err * 1000, "mm", "the closest tool position IK found"
            )
        else:
            screened[i] = q0
    if fail_fast and any(r is not None for r in results):
        return done()

    pm = load_model(urdf, model_id(sequence))
    checker = CollisionChecker(pm, task.scene, task.collision)
    home = np.zeros(pm.nq)
    if not checker.is_valid(home):
        home_detail = "; ".join(checker.contacts(home)[:3]) or "in collision"
        if fail_fast:
            return done()
    loaded = payload_model(pm, task.payload_kg)
    ldata = loaded.createData()
    nominal = np.array([cat.actuators[u.kind].nominal_torque_nm for u in sequence.units])
    previous = home
    for i, t in enumerate(task.targets):
        if results[i] is not None:
            continue
        q_kin = screened.get(i)
        kin_ok = q_kin is not None and checker.is_valid(q_kin)
        if kin_ok and not np.any(previous):
            free = np.asarray(q_kin)[None, :]
        else:
            # From the previous stop: the solution found first is usually the nearest, which
            # makes a short tour; the screen's solution is the fall-back.
            try:
                free = solve_target(pm, checker, t, previous, seed + i)[None, :]
            except PlanningError as exc:
                if kin_ok:
                    free = np.asarray(q_kin)[None, :]
                else:
                    # The screen found the target kinematically: a failure now is a collision.
                    kind = "in collision" if q_kin is not None else "out of reach"
                    results[i] = TargetResult(t.name, kind, 0.0, "", str(exc))
                    if fail_fast:
                        return done()
                    continue
        excess = np.array([_over_torque(loaded, ldata, q, nominal) for q in free])
        ok = free[excess <= 0.0]
        if not len(ok):
            worst = float(excess.min())
            results[i] = TargetResult(
                t.name,
                "over torque",
                worst,
                "N m",
                f"at {task.payload_kg:g} kg payload, above a joint's nominal torque",
            )
            if fail_fast:
                return done()
            continue
        q = ok[0]
        results[i] = TargetResult(t.name, None, q_rad=tuple(float(x) for x in q))
        lower_bound += _leg_lower_bound_s(pm, previous, q)
        previous = q
    return done()


def tour(evaluation: Evaluation, task: Task) -> TourResult:
    """Plan and time home -> each target's chosen solution, in order (rest at each)."""
    sequence = parse_sequence(evaluation.sequence, task.catalogue)
    pm = _planning_model(sequence, task.catalogue)
    checker = CollisionChecker(pm, task.scene, task.collision)
    seed = candidate_seed(_canonical(sequence, task), task.seed)
    stops = [np.zeros(pm.nq)] + [
        np.array(t.q_rad) for t in evaluation.targets if t.q_rad is not None
    ]
    names = ["home"] + [t.name for t in evaluation.targets]
    legs: list[float] = []
    for k in range(1, len(stops)):
        try:
            path = plan_path(
                checker, stops[k - 1], stops[k], timeout_s=LEG_TIMEOUT_S, seed=seed + k
            )
            timed = time_path(pm, path.waypoints, checker=checker, payload_kg=task.payload_kg)
        except PlanningError as exc:
            return TourResult(None, tuple(legs), f"{names[k - 1]} -> {names[k]}: {exc}")
        legs.append(timed.duration_s)
    total = float(sum(legs))
    return TourResult(total if math.isfinite(total) else None, tuple(legs))
