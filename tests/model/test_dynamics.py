"""Dynamics through pinocchio and the static torque margins, against hand computations.

The dynamics are built once per arm and copy nothing per call (issue 13 item 2): every
public helper is held against pinocchio run on an independent copy of the model with the
payload added by hand, over seeded random q, v, a and payloads on several arms."""

from __future__ import annotations

import gc
import math
import threading
import weakref

import numpy as np
import pinocchio as pin
import pytest

from common.model.algorithm import dynamics
from common.model.algorithm.dynamics import (
    PAYLOAD_MODELS_KEPT,
    ArmDynamics,
    arm_dynamics,
    batch_joint_placements,
    center_of_mass,
    dynamics_of,
    gravity_torque,
    mass_matrix,
    rnea,
)
from common.model.algorithm.margins import _batch_gravity, torque_margins
from common.model.catalogue import default_catalogue
from common.model.robot import Robot, build_robot
from common.model.sequence import parse_sequence

G = 9.81
WALL = (0.0, -G, 0.0)  # base on a wall: the planar arm's vertical joint axes become horizontal


def _planar_hand_values(payload_kg: float) -> tuple[float, float]:
    """g(q=0) of H3-L4 with gravity along -y, from catalogue masses and COMs only.

    With gravity (0, -g, 0) the holding torque about a z axis through o is
    sum m g (c - o)_x. At q = 0 no part is rotated, so every x is a sum of offsets.
    """
    cat = default_catalogue()
    t3, t4 = cat.unit_types[3], cat.unit_types[4]
    h, light = cat.actuators["H"], cat.actuators["L"]

    def part(name: str) -> tuple[float, float]:
        p = cat.part(name)
        return p.mass_kg, p.inertial.com_m[0]

    o1 = t3.x01_m  # joint 1's axis, x in the base frame
    unit2_in = o1 + t3.x23_m  # unit 2's input frame, at the end of unit 1's link
    o2 = unit2_in + t4.x01_m  # joint 2's axis
    body1 = [(o1, part(h.casing_out)), (o1, part("link_220"))]
    # Unit 2's fixed side: the twist unit and the casing/actuator in the pivot frame (pivot 0).
    body1 += [(o2, part(n)) for n in (light.twist_unit, light.casing_in, light.actuator)]
    body2 = [
        (o2, part(light.casing_out)),
        (o2, part("link_220")),
        (o2 + t4.x23_m, (payload_kg, 0.0)),
    ]
    g2 = sum(m * G * (x0 + cx - o2) for x0, (m, cx) in body2)
    g1 = sum(m * G * (x0 + cx - o1) for x0, (m, cx) in body1 + body2)
    return g1, g2


@pytest.mark.parametrize("payload_kg", [0.0, 0.4])
def test_planar_two_link_gravity_matches_hand_computation(payload_kg: float) -> None:
    robot = build_robot(parse_sequence("H3-L4"), geometry=False)
    tau = gravity_torque(robot, [0.0, 0.0], payload_kg=payload_kg, gravity_m_s2=WALL)
    g1, g2 = _planar_hand_values(payload_kg)
    assert tau == pytest.approx([g1, g2], rel=1e-9, abs=1e-12)
    assert g1 > g2 > 0  # the hand model is not trivially zero


def test_planar_arm_upright_has_no_gravity_load_and_folded_link_none_on_joint_2() -> None:
    robot = build_robot(parse_sequence("H3-L4"), geometry=False)
    assert np.abs(gravity_torque(robot, [0.3, -1.0])).max() < 1e-12  # axes along gravity
    # Link 2 pointing along gravity: only its parts' lateral offsets remain (none: y = 0).
    tau = gravity_torque(robot, [0.0, math.pi / 2], gravity_m_s2=WALL)
    assert abs(tau[1]) < 1e-12


def test_rnea_at_rest_is_gravity_and_mass_matrix_is_symmetric_positive() -> None:
    robot = build_robot(parse_sequence("H1-H4(pivot=90)-L4(port=30)"), geometry=False)
    q = np.array([0.2, -0.7, 1.1])
    zero = np.zeros(3)
    assert rnea(robot, q, zero, zero, 0.3) == pytest.approx(gravity_torque(robot, q, 0.3))
    m = mass_matrix(robot, q)
    assert np.allclose(m, m.T) and np.linalg.eigvalsh(m).min() > 0
    a = np.array([0.5, -1.0, 2.0])
    assert rnea(robot, q, zero, a) - gravity_torque(robot, q) == pytest.approx(m @ a)


def test_center_of_mass_and_payload_shift_it_towards_the_tool() -> None:
    robot = build_robot(parse_sequence("H3-L4"), geometry=False)
    mass, com = center_of_mass(robot, [0.0, 0.0])
    assert mass == pytest.approx(sum(i.mass for i in robot.model.inertias))
    mass_p, com_p = center_of_mass(robot, [0.0, 0.0], payload_kg=1.0)
    assert mass_p == pytest.approx(mass + 1.0)
    assert com_p[0] > com[0]


def test_batched_gravity_and_kinematics_equal_pinocchio() -> None:
    robot = build_robot(
        parse_sequence("H1-H4(pivot=90)-H4-L4(port=60)-L1(pivot=45)-L2(pivot=90)"), geometry=False
    )
    q = np.random.default_rng(3).uniform(-3, 3, (7, robot.nq))
    rot, pos = batch_joint_placements(robot.model, q)
    g0, gp = _batch_gravity(robot, q, np.array([0.0, 0.0, -G]))
    for k in range(q.shape[0]):
        pin.forwardKinematics(robot.model, robot.data, q[k])
        for j in range(1, robot.model.njoints):
            assert np.allclose(robot.data.oMi[j].rotation, rot[k, j], atol=1e-12)
            assert np.allclose(robot.data.oMi[j].translation, pos[k, j], atol=1e-12)
        assert g0[k] + 0.7 * gp[k] == pytest.approx(gravity_torque(robot, q[k], 0.7), abs=1e-9)


def test_margins_payload_limit_is_tight_and_rule_disagreement_reported() -> None:
    robot = build_robot(
        parse_sequence("H1-H4(pivot=90)-H4-L4-L1(pivot=90)-L2(pivot=90)"), geometry=False
    )
    bare = torque_margins(robot)
    assert bare.max_payload_kg is not None and 0 < bare.max_payload_kg < 10
    # At the largest payload some joint sits exactly at nominal; a bit more breaks it.
    at = torque_margins(robot, bare.max_payload_kg)
    assert max(j.worst_torque_nm / j.nominal_nm for j in at.joints) >= 1 - 1e-6
    over = torque_margins(robot, bare.max_payload_kg + 0.05)
    assert not over.ok_nominal
    # The epsilon rule allows this arm (3 H, 3 L) but the torques say otherwise here.
    assert all(j.epsilon_ok for j in over.joints)
    assert over.disagreements and all("epsilon rule allows" in d for d in over.disagreements)
    for j in bare.joints:
        assert j.margin_nominal == pytest.approx(1 - j.worst_torque_nm / j.nominal_nm)
        worst = abs(
            gravity_torque(robot, j.worst_q_rad)[robot.kinematics.joint_names.index(j.joint)]
        )
        assert worst == pytest.approx(j.worst_torque_nm, rel=1e-9)  # the pose is real


def test_margins_worst_case_beats_dense_random_sampling() -> None:
    robot = build_robot(parse_sequence("H1-H4(pivot=90)-L4(port=30)"), geometry=False)
    margins = torque_margins(robot, 0.2)
    q = np.random.default_rng(99).uniform(-2.96, 2.96, (3000, robot.nq))
    g0, gp = _batch_gravity(robot, q, np.array([0.0, 0.0, -G]))
    dense = np.abs(g0 + 0.2 * gp).max(axis=0)
    worst = np.array([j.worst_torque_nm for j in margins.joints])
    assert np.all(worst >= dense * (1 - 1e-3))


def test_epsilon_rule_forbids_four_light_modules_that_the_torques_allow() -> None:
    robot = build_robot(parse_sequence("H1-L1-L1-L1-L1"), geometry=False)  # all axes vertical
    margins = torque_margins(robot)
    assert margins.ok_nominal and margins.max_payload_kg == math.inf
    assert not margins.joints[1].epsilon_ok and margins.joints[1].same_kind_from_here == 4
    assert any("epsilon rule forbids" in d for d in margins.disagreements)


def test_negative_payload_is_rejected() -> None:
    robot = build_robot(parse_sequence("H3-L4"), geometry=False)
    with pytest.raises(ValueError, match="payload -1"):
        gravity_torque(robot, [0, 0], payload_kg=-1)


# Built once, no copy per call (issue 13 item 2).

ARMS = (
    "H3-L4",
    "H1-H4(pivot=90)-L4(port=30)",
    "H1-H4(pivot=90)-H4(port=90)-L1-L4(port=90)-L2",
    "H2(pivot=90)-H4(pivot=-45)-H4(pivot=-45,port=90)-L2(pivot=90)-L4(port=30)-L1(pivot=90)",
)


def _reference(robot: Robot, payload_kg: float, gravity: tuple[float, float, float]) -> pin.Model:
    """An independent model: the robot's, copied, with the payload's inertia added by hand."""
    model = pin.Model(robot.model)
    model.gravity = pin.Motion(np.array(gravity), np.zeros(3))
    frame = model.frames[model.getFrameId("tool")]
    point = pin.Inertia(payload_kg, frame.placement.translation, np.zeros((3, 3)))
    model.inertias[frame.parentJoint] = model.inertias[frame.parentJoint] + point
    return model


@pytest.fixture(scope="module", params=ARMS)
def robot(request: pytest.FixtureRequest) -> Robot:
    return build_robot(parse_sequence(request.param), geometry=False)


@pytest.mark.parametrize("gravity", [(0.0, 0.0, -9.81), WALL])
def test_public_api_agrees_with_raw_pinocchio(
    robot: Robot, gravity: tuple[float, float, float]
) -> None:
    rng = np.random.default_rng(len(robot.sequence.units))
    dyn = arm_dynamics(robot, gravity)
    lo, hi = robot.model.lowerPositionLimit, robot.model.upperPositionLimit
    for payload in (0.0, 0.25, 1.3, *rng.uniform(0.01, 3.0, 5)):
        ref = _reference(robot, float(payload), gravity)
        data = ref.createData()
        for _ in range(12):
            q, v, a = rng.uniform(lo, hi), rng.normal(size=robot.nq), rng.normal(size=robot.nq)
            g_ref = pin.computeGeneralizedGravity(ref, data, q).copy()
            assert gravity_torque(dyn, q, payload) == pytest.approx(g_ref, rel=1e-12, abs=1e-12)
            # The Robot form goes through the per-robot cache: the same numbers.
            assert gravity_torque(robot, q, payload, gravity) == pytest.approx(g_ref, abs=1e-12)
            tau_ref = pin.rnea(ref, data, q, v, a).copy()
            assert np.abs(tau_ref).max() > 1e-3  # a loaded state: the comparison means something
            assert rnea(dyn, q, v, a, payload) == pytest.approx(tau_ref, rel=1e-12, abs=1e-12)
            assert rnea(dyn, q, 0 * v, 0 * a, payload) == pytest.approx(g_ref, abs=1e-12)
            m_ref = pin.crba(ref, data, q)
            m_ref = np.triu(m_ref) + np.triu(m_ref, 1).T
            assert mass_matrix(dyn, q, payload) == pytest.approx(m_ref, rel=1e-12, abs=1e-14)
            pin.forwardKinematics(ref, data, q)
            masses = [ref.inertias[j].mass for j in range(ref.njoints)]
            com = sum(
                m * data.oMi[j].act(ref.inertias[j].lever) for j, m in enumerate(masses)
            ) / sum(masses)
            total, com_api = center_of_mass(dyn, q, payload)
            assert total == pytest.approx(sum(masses)) and com_api == pytest.approx(com)


def test_results_do_not_alias_the_reused_data(robot: Robot) -> None:
    # No copy is made of pinocchio's results (dynamics._FRESH): this holds pinocchio to
    # returning arrays that a later call on the same data does not change.
    dyn = arm_dynamics(robot)
    q1, q2 = np.full(robot.nq, 0.4), np.full(robot.nq, -1.1)
    for arm in (dyn, robot):
        for payload in (0.0, 0.5):
            results = [
                gravity_torque(arm, q1, payload),
                rnea(arm, q1, q2, q1, payload),
                mass_matrix(arm, q1, payload),
            ]
            kept = [r.copy() for r in results]
            gravity_torque(arm, q2, payload)
            rnea(arm, q2, q1, q2, payload)
            mass_matrix(arm, q2, payload)
            for result, before in zip(results, kept, strict=True):
                assert np.array_equal(result, before)


def test_built_once_no_copy_per_call(robot: Robot) -> None:
    dyn = arm_dynamics(robot)
    assert dyn.model is robot.model  # default gravity: the robot's own model, not a copy
    assert dynamics_of(robot) is dynamics_of(robot)  # the Robot form is cached
    pair = dyn.with_payload(0.7)
    gravity_torque(dyn, np.zeros(robot.nq), 0.7)
    assert dyn.with_payload(0.7) is pair  # one model per payload value, kept
    assert dyn.with_payload(0.0) == (dyn.model, dyn.data)
    wall = arm_dynamics(robot, WALL)
    assert wall.model is not robot.model and np.allclose(robot.model.gravity.linear, [0, 0, -9.81])
    # Payload models are bounded: the oldest value goes first.
    for k in range(PAYLOAD_MODELS_KEPT + 3):
        dyn.with_payload(1.0 + k)
    assert len(dyn._payloads) == PAYLOAD_MODELS_KEPT and 0.7 not in dyn._payloads


def test_each_thread_has_its_own_data_and_the_cache_dies_with_the_robot() -> None:
    robot = build_robot(parse_sequence("H1-H4(pivot=90)-L4(port=30)"), geometry=False)
    mine = dynamics_of(robot)
    other: list[ArmDynamics] = []
    thread = threading.Thread(target=lambda r: other.append(dynamics_of(r)), args=(robot,))
    thread.start()
    thread.join()
    assert other[0] is not mine and other[0].data is not mine.data
    key, ref = id(robot), weakref.ref(robot)
    assert key in dynamics._CACHE
    other.clear()
    del robot, mine
    gc.collect()
    assert ref() is None and key not in dynamics._CACHE


def test_margins_take_the_built_dynamics_and_agree_with_the_robot_form() -> None:
    robot = build_robot(parse_sequence("H1-H4(pivot=90)-L4(port=30)"), geometry=False)
    by_dyn, by_robot = torque_margins(arm_dynamics(robot), 0.3), torque_margins(robot, 0.3)
    assert by_dyn == by_robot and by_dyn.max_payload_kg is not None
    wall = torque_margins(robot, gravity_m_s2=WALL)
    assert wall != torque_margins(robot)  # the gravity really changes the load


@pytest.mark.parametrize("bad", [-1.0, math.nan, math.inf])
def test_bad_payload_and_gravity_are_refused_with_the_value(bad: float) -> None:
    dyn = arm_dynamics(build_robot(parse_sequence("H3-L4"), geometry=False))
    with pytest.raises(ValueError, match=f"payload {bad!r} kg: expected a finite mass >= 0"):
        gravity_torque(dyn, [0, 0], bad)
    with pytest.raises(ValueError, match="expected 3 finite numbers"):
        gravity_torque(dyn, [0, 0], gravity_m_s2=(0.0, bad))
    with pytest.raises(ValueError, match=r"this ArmDynamics was built for \(0.0, 0.0, -9.81\)"):
        gravity_torque(dyn, [0, 0], gravity_m_s2=WALL)  # silently ignoring it would be wrong
    with pytest.raises(TypeError, match="expected an ArmDynamics or a Robot"):
        gravity_torque("H3-L4", [0, 0])  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="q has 3 values: expected 2"):
        gravity_torque(dyn, [0, 0, 0])
    with pytest.raises(ValueError, match="v has 1 values: expected 2"):
        rnea(dyn, [0, 0], [0], [0, 0])


def test_gravity_torque_takes_any_q_shape_pinocchio_or_the_checked_path_accepts(
    robot: Robot,
) -> None:
    # The fast path hands an ndarray straight to pinocchio; whatever pinocchio refuses takes
    # the checked path, so the accepted forms and the error message stay as documented.
    dyn = arm_dynamics(robot)
    q = np.linspace(-0.5, 0.5, robot.nq)
    expected = gravity_torque(dyn, q.tolist())
    for form in (q, q.reshape(1, -1), q.reshape(-1, 1), q.astype(np.float32)):
        assert np.allclose(gravity_torque(dyn, form), expected, atol=1e-5)
        assert np.allclose(gravity_torque(robot, form), expected, atol=1e-5)
    assert np.array_equal(
        gravity_torque(dyn, np.zeros(robot.nq, dtype=int)), gravity_torque(dyn, np.zeros(robot.nq))
    )
    with pytest.raises(ValueError, match=f"q has {robot.nq + 1} values: expected {robot.nq}"):
        gravity_torque(robot, np.zeros(robot.nq + 1))
