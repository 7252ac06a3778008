"""IK (common.model.algorithm.ik): success on random reachable goals, refusal, determinism, limits,
collision checks, other joint kinds. Every solution is checked by pinocchio's own FK."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from common.model.algorithm.ik import IKResult, PoseGoal, ik_chain, solve_ik
from services.planner.collision import CollisionChecker
from services.planner.model import PlanningModel, model_from_sequence

SIX_DOF = (
    "H1-H4(pivot=90)-H4(port=90)-L1-L4(port=90)-L2",
    "H1-H4-H4-L1-L4-L2",
    "H2-H4(pivot=90)-H3(port=90)-L1-L4(pivot=45)-L2",
)
THREE_DOF = ("H1-L3(pivot=90,port=45)-L1", "H4(pivot=75)-H3(pivot=-45)-L1")
TOL_M, TOL_RAD = 1e-4, 1e-3
GOALS = 200


def _tool(pm: PlanningModel, q: np.ndarray) -> pin.SE3:
    data = pm.model.createData()
    pin.framesForwardKinematics(pm.model, data, q)
    return data.oMf[pm.tool_frame_id]


def _reachable_goals(pm: PlanningModel, count: int, seed: int, pose: bool):
    """(goal, random start) pairs: goals are the tool poses of random collision-free q."""
    checker = CollisionChecker(pm)
    rng = np.random.default_rng(seed)
    lo, hi = pm.limits.lower_rad, pm.limits.upper_rad
    out = []
    while len(out) < count:
        q = rng.uniform(lo, hi)
        if checker.is_valid(q):
            m = _tool(pm, q)
            goal = PoseGoal(m.translation.copy(), m.rotation.copy() if pose else None)
            out.append((goal, rng.uniform(lo, hi)))
    return out


def _check_solution(pm: PlanningModel, goal: PoseGoal, result: IKResult) -> None:
    m = _tool(pm, result.q)
    assert np.linalg.norm(m.translation - goal.position_m) <= TOL_M
    if goal.rotation is not None:
        assert np.linalg.norm(pin.log3(m.rotation.T @ goal.rotation)) <= TOL_RAD
    assert np.all(result.q >= pm.limits.lower_rad) and np.all(result.q <= pm.limits.upper_rad)
    assert np.isclose(result.position_error_m, np.linalg.norm(m.translation - goal.position_m))


@pytest.mark.parametrize(
    ("sequence", "pose"), [(s, True) for s in SIX_DOF] + [(s, False) for s in THREE_DOF]
)
def test_random_reachable_goals_are_solved(sequence, pose):
    pm = model_from_sequence(sequence)
    goals = _reachable_goals(pm, GOALS, seed=len(sequence), pose=pose)
    solved = 0
    for k, (goal, start) in enumerate(goals):
        result = solve_ik(pm.model, goal, q_seed=start, seed=k, tol_m=TOL_M, tol_rad=TOL_RAD)
        if result.success:
            solved += 1
            _check_solution(pm, goal, result)
    assert solved >= 0.995 * GOALS, f"{sequence}: {solved}/{GOALS}"


def test_position_goals_on_a_six_dof_arm_and_the_seed_is_tried_first():
    pm = model_from_sequence(SIX_DOF[1])
    for goal, start in _reachable_goals(pm, 20, seed=5, pose=False):
        result = solve_ik(pm.model, goal, q_seed=start)
        assert result.success
        _check_solution(pm, goal, result)
    # A goal a hair away from the seed's own tool pose is solved from the seed, nearby.
    q = np.array([0.3, -0.5, 0.8, 0.1, -0.4, 0.2])
    m = _tool(pm, q + 0.01)
    near = solve_ik(pm.model, PoseGoal(m.translation, m.rotation), q_seed=q)
    assert near.success and near.attempts == 1 and np.linalg.norm(near.q - q) < 0.05


def test_unreachable_goals_are_refused_with_the_best_distance():
    pm = model_from_sequence(SIX_DOF[0])
    far = solve_ik(pm.model, PoseGoal(np.array([3.0, 0.0, 0.3]), np.eye(3)), q_seed=np.zeros(6))
    assert not far.success and far.attempts == 0  # beyond the reach bound: no search at all
    assert far.position_error_m > 2.0  # at least that far beyond the reach
    # Within the reach sphere, but a pose the arm cannot take (the tool inside the base).
    inside = solve_ik(pm.model, PoseGoal(np.array([0.0, 0.0, 0.01]), np.eye(3)), q_seed=np.zeros(6))
    assert not inside.success and inside.attempts > 1
    m = _tool(pm, inside.q)  # the best configuration seen, and its true distance
    assert np.isclose(inside.position_error_m, np.linalg.norm(m.translation - [0, 0, 0.01]))
    assert inside.position_error_m > TOL_M or inside.orientation_error_rad > TOL_RAD
    arm3 = model_from_sequence(THREE_DOF[0])
    result = solve_ik(arm3.model, PoseGoal(np.array([0.0, 0.0, -0.05])), q_seed=np.zeros(3))
    assert not result.success and result.position_error_m > TOL_M


def test_same_seed_same_answer_and_other_seeds_explore():
    pm = model_from_sequence(SIX_DOF[0])
    goals = _reachable_goals(pm, 10, seed=3, pose=True)
    differ = 0
    for goal, start in goals:
        a = solve_ik(pm.model, goal, q_seed=start, seed=7)
        b = solve_ik(pm.model, goal, q_seed=start, seed=7)
        assert a.success and np.array_equal(a.q, b.q) and a.iterations == b.iterations
        far_start = -start  # a different first attempt, another branch likely
        c = solve_ik(pm.model, goal, q_seed=far_start, seed=8)
        differ += not np.allclose(a.q, c.q, atol=1e-3)
    assert differ > 0


def test_collision_check_rejects_solutions_and_the_search_goes_on():
    pm = model_from_sequence(SIX_DOF[1])
    ((goal, start),) = _reachable_goals(pm, 1, seed=9, pose=True)
    first = solve_ik(pm.model, goal, q_seed=start)
    assert first.success
    # Forbid the first solution's branch (elbow sign of joint 3): another one must be found.
    sign = np.sign(first.q[2])
    other = solve_ik(pm.model, goal, q_seed=start, collision_check=lambda q: q[2] * sign < 0)
    assert other.success and other.q[2] * sign < 0 and len(other.rejected) >= 1
    _check_solution(pm, goal, other)
    never = solve_ik(pm.model, goal, q_seed=start, collision_check=lambda q: False)
    assert not never.success and len(never.rejected) > 1


def test_joint_limits_are_respected():
    pm = model_from_sequence(THREE_DOF[0])
    lo, hi = pm.limits.lower_rad / 3, pm.limits.upper_rad / 3  # a narrower box
    for goal, _ in _reachable_goals(pm, 30, seed=4, pose=False):
        result = solve_ik(pm.model, goal, q_seed=np.zeros(3), joint_limits=(lo, hi))
        assert np.all(result.q >= lo) and np.all(result.q <= hi)
        if result.success:
            assert np.linalg.norm(_tool(pm, result.q).translation - goal.position_m) <= TOL_M


def test_other_joint_kinds_and_bad_input():
    # A chain of RY, prismatic X, an unaligned revolute and RZ, with a frame at its end.
    model = pin.Model()
    axis = np.array([1.0, 1.0, 0.0]) / np.sqrt(2)
    joints = [
        pin.JointModelRY(),
        pin.JointModelPX(),
        pin.JointModelRevoluteUnaligned(axis),
        pin.JointModelRZ(),
    ]
    parent = 0
    for k, joint in enumerate(joints):
        placement = pin.SE3(pin.rpy.rpyToMatrix(0.1 * k, 0.2, -0.3), np.array([0.0, 0.0, 0.2]))
        parent = model.addJoint(parent, joint, placement, f"j{k}")
        model.appendBodyToJoint(parent, pin.Inertia.Random(), pin.SE3.Identity())
    model.lowerPositionLimit = np.array([-2.0, -0.1, -2.0, -2.0])
    model.upperPositionLimit = np.array([2.0, 0.3, 2.0, 2.0])
    model.addFrame(
        pin.Frame("tip", parent, 0, pin.SE3(np.eye(3), np.array([0.1, 0, 0])), pin.OP_FRAME)
    )
    assert list(ik_chain(model, "tip").kind) == [0, 1, 0, 0]
    data = model.createData()
    rng = np.random.default_rng(0)
    for _ in range(20):
        q = rng.uniform(model.lowerPositionLimit, model.upperPositionLimit)
        pin.framesForwardKinematics(model, data, q)
        goal = PoseGoal(data.oMf[model.getFrameId("tip")].translation.copy())
        result = solve_ik(model, goal, q_seed=np.zeros(4), frame="tip")
        assert result.success
        pin.framesForwardKinematics(model, data, result.q)
        assert (
            np.linalg.norm(data.oMf[model.getFrameId("tip")].translation - goal.position_m) <= TOL_M
        )
    with pytest.raises(ValueError, match="6 or more joints"):
        solve_ik(model, PoseGoal(np.zeros(3), np.eye(3)), q_seed=np.zeros(4), frame="tip")
    with pytest.raises(ValueError, match="q_seed must be 4"):
        solve_ik(model, PoseGoal(np.zeros(3)), q_seed=np.zeros(3), frame="tip")
    with pytest.raises(ValueError, match="no frame"):
        ik_chain(model, "nowhere")
