"""The planning core, without Zenoh: scene, collision, IK, planning, timing, errors."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pinocchio as pin
import pytest

from common.fabric.exceptions import MessageError, PlanningError
from common.fabric.messages import Obstacle, PlanRequest, Pose, Scene, Trajectory
from common.model.scene import farm_cell_scene, load_scene, scene_targets
from services.planner.collision import CollisionChecker
from services.planner.ik import PoseGoal, solve_goal
from services.planner.model import model_from_sequence
from services.planner.motion import (
    PlanOptions,
    options_from_request,
    plan_motion,
    plan_motion_arrays,
)
from services.planner.reply import encode_planned, encode_trajectory
from services.planner.timing import payload_model
from tests.planner_check import (
    dense_configurations,
    first_collision,
    pair_distances,
    reference_geometry,
)

DEFAULT_ARM = "H1-L3(pivot=90,port=45)-L1"
SIX_DOF = "H1-H4-H4-L1-L4-L2"


@pytest.fixture(scope="module")
def farm() -> Scene:
    return farm_cell_scene()


@pytest.fixture(scope="module")
def arm3():
    return model_from_sequence(DEFAULT_ARM)


@pytest.fixture(scope="module")
def arm6():
    return model_from_sequence(SIX_DOF)


@pytest.fixture(scope="module")
def farm3(arm3, farm) -> CollisionChecker:
    return CollisionChecker(arm3, farm)


@pytest.fixture(scope="module")
def plants(arm3, farm, farm3) -> dict[str, np.ndarray]:
    """IK solutions of the farm cell's plant positions, from the home pose."""
    out = {}
    for name, position in scene_targets(farm).items():
        out[name] = solve_goal(arm3, PoseGoal(position), np.zeros(3), checker=farm3)
    return out


def _tool(pm, q):
    data = pm.model.createData()
    pin.framesForwardKinematics(pm.model, data, np.asarray(q))
    return data.oMf[pm.tool_frame_id]


def test_farm_cell_plants_are_reachable_collision_free(arm3, farm, farm3, plants):
    targets = scene_targets(farm)
    assert len(targets) >= 3
    for name, q in plants.items():
        assert np.linalg.norm(_tool(arm3, q).translation - targets[name]) < 2e-4, name
        assert farm3.is_valid(q), name
    # The plants are inside the cell: between its walls, above its tray, below its light.
    boxes = {o.name: o for o in farm.obstacles}
    tray, light = boxes["tray"], boxes["light_panel"]
    for position in targets.values():
        assert tray.pose.position[2] + tray.size[2] / 2 < position[2]
        assert position[2] < light.pose.position[2] - light.size[2] / 2
        assert abs(position[1]) < boxes["left_wall"].pose.position[1]
        assert (
            tray.pose.position[0] - tray.size[0] / 2
            < position[0]
            < boxes["back_wall"].pose.position[0]
        )


def test_scene_file_errors_name_the_problem(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text('{"obstacles": [{"name": "b", "shape": "box", "pose": {"position": [0, 0]}}]}')
    with pytest.raises(MessageError, match=r"bad\.json"):
        load_scene(bad)
    with pytest.raises(MessageError, match="cannot read"):
        load_scene(tmp_path / "missing.json")


@pytest.mark.parametrize("arm", ["arm6", "arm3"])  # arm3 has self pairs, arm6 none
def test_lower_bounds_never_exceed_exact_distances(arm, farm, request):
    pm = request.getfixturevalue(arm)
    # The farm's boxes and cylinders, and a ball: every obstacle kind of the compiled bounds.
    ball = Obstacle(name="ball", shape="sphere", pose=Pose(position=(0.2, -0.1, 0.3)), radius=0.06)
    checker = CollisionChecker(pm, Scene(obstacles=(*farm.obstacles, ball)))
    rng = np.random.default_rng(3)
    qs = rng.uniform(pm.limits.lower_rad, pm.limits.upper_rad, (60, pm.nq))
    batch = checker._bounds(qs)
    for q, batched in zip(qs, batch, strict=True):
        bounds = checker._lower_bounds(q)
        assert np.array_equal(bounds, batched)
        pin.forwardKinematics(checker.model, checker.data, q)
        pin.updateGeometryPlacements(checker.model, checker.data, checker.geom, checker.gdata)
        exact = np.array([checker._exact_margin(k) for k in range(bounds.size)])
        free = exact > 0  # coal's penetration depth is not a distance: compare free pairs
        assert np.all(bounds[free] <= exact[free] + 1e-9)
        assert (checker.clearance(q) > 0) == bool(np.all(free))


def test_motion_check_finds_a_collision_between_two_free_states(arm3):
    # A thin plate in the x-z plane; the tool (at 54° azimuth for q1 = 0) swings across it.
    wall = Obstacle(
        name="wall", shape="box", pose=Pose(position=(0.3, 0.0, 0.2)), size=(0.3, 0.02, 0.5)
    )
    checker = CollisionChecker(arm3, Scene(obstacles=(wall,)))
    a, b = np.array([np.radians(-94.0), 2.0, 0.0]), np.array([np.radians(-14.0), 2.0, 0.0])
    assert checker.is_valid(a) and checker.is_valid(b)
    assert not checker.motion_valid(a, b)
    assert checker.motion_valid(a, a + np.array([0.1, 0.0, 0.0]))


def _plan(pm, checker, start, goal, **options):
    options.setdefault("timeout_s", 30.0)  # a loaded CI machine must not turn into a failure
    return plan_motion(pm, checker, np.asarray(start, float), goal, PlanOptions(**options))


def _queries(pm, checker, count, seed):
    rng = np.random.default_rng(seed)
    out = []
    while len(out) < count:
        q = rng.uniform(pm.limits.lower_rad, pm.limits.upper_rad)
        if checker.is_valid(q):
            out.append(q)
    return list(zip(out[::2], out[1::2], strict=True))


@pytest.fixture(scope="module")
def farm_plans(arm3, farm3, plants):
    """Plans in the farm cell: home to a plant, plant to plant, and random hard ones."""
    plans = [_plan(arm3, farm3, np.zeros(3), plants["plant_1"])]
    plans.append(_plan(arm3, farm3, plants["plant_1"], plants["plant_3"]))
    queries = _queries(arm3, farm3, 12, seed=7)
    plans += [_plan(arm3, farm3, a, b, seed=1) for a, b in queries[:6]]
    # OMPL alone (no roadmap), so that its paths are re-checked too.
    plans += [_plan(arm3, farm3, a, b, seed=1, roadmap=False) for a, b in queries[6:]]
    return plans


@pytest.fixture(scope="module")
def six_dof_plans(arm6, farm):
    checker = CollisionChecker(arm6, farm)
    queries = _queries(arm6, checker, 8, seed=11)
    return [_plan(arm6, checker, a, b, roadmap=k % 2 == 0) for k, (a, b) in enumerate(queries)]


def test_planned_trajectories_are_collision_free_under_a_dense_recheck(
    arm3, arm6, farm, farm_plans, six_dof_plans
):
    planners = {p.stats["planner"] for p in farm_plans + six_dof_plans}
    assert {"RRTConnect", "roadmap", "direct"} <= planners  # every kind of path is exercised
    assert any(
        p.stats["waypoints"] > 2 and p.stats["stops"] < p.stats["waypoints"] - 2
        for p in farm_plans + six_dof_plans
    )  # and blended waypoints
    for pm, plans in ((arm3, farm_plans), (arm6, six_dof_plans)):
        model, geom = reference_geometry(pm.urdf, pm.srdf, farm)
        for plan in plans:
            dense = dense_configurations(model, plan)
            assert len(dense) > len(plan.points)
            assert first_collision(model, geom, dense) is None


def test_limits_hold_on_the_sampled_trajectory(arm3, arm6, farm_plans, six_dof_plans):
    for pm, plans in ((arm3, farm_plans), (arm6, six_dof_plans)):
        lim = pm.limits
        model = payload_model(pm, 0.0)
        data = model.createData()
        for plan in plans:
            q = np.array([p.q for p in plan.points])
            v = np.array([p.v for p in plan.points])
            a = np.array([p.a for p in plan.points])
            t = np.array([p.t for p in plan.points])
            assert np.all(np.diff(t) > 0)
            assert np.all(q >= lim.lower_rad - 1e-9) and np.all(q <= lim.upper_rad + 1e-9)
            assert np.all(np.abs(v) <= lim.velocity_rad_s * (1 + 1e-6))
            assert np.all(np.abs(a) <= lim.acceleration_rad_s2 * (1 + 1e-6))
            # Finite differences agree with the reported velocities: the samples are a motion.
            assert np.allclose(
                np.diff(q, axis=0) / np.diff(t)[:, None], (v[1:] + v[:-1]) / 2, atol=2e-3
            )
            tau = np.array([pin.rnea(model, data, q[i], v[i], a[i]) for i in range(len(q))])
            assert np.all(np.abs(tau) <= lim.effort_nm)
            assert np.isclose(np.max(np.abs(tau) / lim.effort_nm), plan.stats["max_torque_ratio"])
            assert plan.points[0].v == (0.0,) * pm.nq and plan.points[-1].v == (0.0,) * pm.nq


def test_torques_above_the_limit_slow_the_trajectory_down(arm3):
    checker = CollisionChecker(arm3, None)
    start, goal = np.array([0.0, -1.5, 0.0]), np.array([0.5, -2.5, 0.0])  # lifts 2 kg
    fast = _plan(arm3, checker, start, goal, payload_kg=2.0)
    q = np.array([p.q for p in fast.points])
    model = payload_model(arm3, 2.0)
    data = model.createData()
    zero = np.zeros(3)
    gravity = max(
        np.max(np.abs(pin.rnea(model, data, qi, zero, zero)) / arm3.limits.effort_nm) for qi in q
    )
    assert gravity < fast.stats["max_torque_ratio"]
    limit = (gravity + fast.stats["max_torque_ratio"]) / 2
    slow = _plan(arm3, checker, start, goal, payload_kg=2.0, torque_limit_ratio=limit)
    assert slow.stats["time_scale"] > 1.0
    assert slow.stats["duration_s"] > fast.stats["duration_s"]
    assert slow.stats["max_torque_ratio"] <= limit + 1e-6
    with pytest.raises(PlanningError) as err:
        _plan(arm3, checker, start, goal, payload_kg=8.0)
    assert err.value.kind == "unreachable" and "N·m" in str(err.value)


def test_same_seed_same_plan(arm3, farm3):
    ((a, b),) = _queries(arm3, farm3, 2, seed=21)
    first = _plan(arm3, farm3, a, b, seed=5, roadmap=False)
    again = _plan(arm3, farm3, a, b, seed=5, roadmap=False)
    assert first.stats["planner"] == "RRTConnect"
    assert first.points == again.points and first.stats["path"] == again.stats["path"]
    others = [_plan(arm3, farm3, a, b, seed=s, roadmap=False).stats["path"] for s in (6, 7, 8)]
    assert any(path != first.stats["path"] for path in others)


def test_roadmap_plans_do_not_depend_on_earlier_queries(arm3, farm, farm3, farm_plans):
    # farm3's roadmap has checked edges for the earlier plans; a fresh one has checked none.
    fresh = CollisionChecker(arm3, farm)
    hard = [(a, b) for a, b in _queries(arm3, farm3, 16, seed=23) if not farm3.motion_valid(a, b)]
    used = [_plan(arm3, farm3, a, b) for a, b in hard]
    assert any(p.stats["planner"] == "roadmap" for p in used)
    for (a, b), warm in zip(hard, used, strict=True):
        assert _plan(arm3, fresh, a, b).points == warm.points


def test_ik_full_pose_on_six_dof(arm6):
    rng = np.random.default_rng(2)
    q_true = rng.uniform(-1.5, 1.5, 6)
    oMt = _tool(arm6, q_true)
    q = solve_goal(arm6, PoseGoal(oMt.translation.copy(), oMt.rotation.copy()), np.zeros(6))
    reached = _tool(arm6, q)
    assert np.linalg.norm(reached.translation - oMt.translation) < 2e-4
    assert np.linalg.norm(pin.log3(reached.rotation.T @ oMt.rotation)) < 2e-3
    assert np.all(q >= arm6.limits.lower_rad) and np.all(q <= arm6.limits.upper_rad)
    assert solve_goal(arm6, PoseGoal(oMt.translation.copy()), np.zeros(6), seed=4).shape == (6,)


def _kind(fn, *args, **kwargs) -> tuple[str, str]:
    with pytest.raises(PlanningError) as err:
        fn(*args, **kwargs)
    return err.value.kind, str(err.value)


def test_error_kinds(arm3, arm6, farm3, plants):
    kind, message = _kind(_plan, arm3, farm3, np.zeros(3), PoseGoal(np.array([1.0, 0, 0.3])))
    assert kind == "unreachable" and "mm away" in message
    rng = np.random.default_rng(0)
    hit = next(
        q
        for q in (rng.uniform(-2.9, 2.9, 3) for _ in range(1000))
        if any(d <= 0.0 and "scene/" in farm3.pair_name(k) for k, d in farm3.near(q))
    )
    kind, message = _kind(_plan, arm3, farm3, hit, plants["plant_2"])
    assert kind == "start_in_collision" and "scene/" in message and "in contact" in message
    kind, message = _kind(_plan, arm3, farm3, np.zeros(3), hit)
    assert kind == "goal_in_collision" and "scene/" in message
    assert _kind(_plan, arm3, farm3, np.zeros(3), np.zeros(2))[0] == "bad_request"
    kind, message = _kind(_plan, arm3, farm3, np.zeros(3), np.array([0, 0, 4.0]))
    assert kind == "bad_request" and "joint_3" in message
    kind, _ = _kind(
        _plan, arm3, farm3, np.zeros(3), plants["plant_1"], timeout_s=1e-3, roadmap=False
    )
    assert kind == "timeout"
    kind, _ = _kind(_plan, arm3, farm3, np.zeros(3), PoseGoal(np.zeros(3), np.eye(3)))
    assert kind == "bad_request"  # a pose goal on 3 joints
    for options in ({"planner": "Dijkstra"}, {"padding": -1}, {"speed": 2}, {"seed": "x"}):
        request = PlanRequest.from_dict({"goal": {"joints": [0, 0, 0]}, "options": options})
        assert _kind(options_from_request, request)[0] == "bad_request"


def _padding_starts(pm, checker, count, seed):
    """Configurations inside the padding of some pair (by at least 0.5 mm), in contact with
    nothing: the kind of start an arm can power up at."""
    rng = np.random.default_rng(seed)
    out = []
    while len(out) < count:
        q = rng.uniform(pm.limits.lower_rad, pm.limits.upper_rad)
        if -0.004 < checker.clearance(q) <= 0.0:
            near = checker.near(q)
            if near and near[0][1] > 5e-4:
                out.append(q)
    return out


def test_a_start_inside_the_padding_plans_out_without_closing_the_near_pairs(arm3, farm, farm3):
    model, geom = reference_geometry(arm3.urdf, arm3.srdf, farm)
    starts = _padding_starts(arm3, farm3, 4, seed=31)
    goals = [b for _, b in _queries(arm3, farm3, 8, seed=32)]
    for start, goal in zip(starts, goals, strict=False):
        plan = _plan(arm3, farm3, start, goal, seed=2)
        assert np.allclose(plan.points[0].q, start) and np.allclose(plan.points[-1].q, goal)
        escape = plan.stats["escape"]
        assert farm3.is_valid(np.array(escape["to"])) and escape["near"]
        _held_to_start_distances(arm3, farm, plan)
        names = [n["pair"] for n in escape["near"]]
        dist = pair_distances(model, geom, dense_configurations(model, plan), names)
        padding = np.array([0.01 if "scene/" in n else 0.005 for n in names])
        assert np.all(dist.max(axis=0) >= padding)  # every near pair clears its padding


def test_a_start_in_contact_is_refused_with_the_parts_and_the_rest_pose(arm3, farm3, plants):
    rng = np.random.default_rng(0)
    hit = next(
        q
        for q in (rng.uniform(-2.9, 2.9, 3) for _ in range(5000))
        if any(d <= 0.0 for _, d in farm3.near(q))
    )
    kind, message = _kind(_plan, arm3, farm3, hit, plants["plant_2"])
    assert kind == "start_in_collision" and "in contact" in message and " - " in message
    assert "by hand" in message
    rest = dataclasses.replace(arm3, rest_pose_rad=(0.1, -0.2, 0.3))
    kind, message = _kind(_plan, rest, farm3, hit, plants["plant_2"])
    assert kind == "start_in_collision" and "rest pose [5.7, -11.5, 17.2] deg" in message


def test_the_fast_reply_encoding_accepts_and_refuses_what_the_schema_does(farm_plans):
    for plan in farm_plans[:4]:
        data, encoding = encode_trajectory(plan)
        assert encoding == "application/json"
        assert json.loads(data) == json.loads(plan.to_json())
        assert Trajectory.from_json(data) == Trajectory.from_json(plan.to_json())
    plan = farm_plans[0]
    middle = len(plan.points) // 2
    bad_points = {
        "nan": dataclasses.replace(plan.points[middle], q=(math.nan,) * 3),
        "short": dataclasses.replace(plan.points[middle], v=(0.0, 0.0)),
        "late": dataclasses.replace(plan.points[middle], t=-1.0),
        "bool": dataclasses.replace(plan.points[middle], a=(True, 0.0, 0.0)),
    }
    bad_plans = [
        dataclasses.replace(plan, points=(*plan.points[:middle], p, *plan.points[middle + 1 :]))
        for p in bad_points.values()
    ]
    bad_plans.append(dataclasses.replace(plan, stats={**plan.stats, "x": [1.0, math.inf]}))
    for bad in bad_plans:
        with pytest.raises(MessageError):
            bad.to_json()  # the full validation refuses it ...
        with pytest.raises(MessageError):
            encode_trajectory(bad)  # ... and so does the fast one


def test_the_reply_written_from_the_arrays_is_the_trajectorys(arm3, farm3, plants):
    start = np.zeros(3)
    for name in ("plant_1", "plant_3"):
        motion = plan_motion_arrays(arm3, farm3, start, plants[name], PlanOptions(seed=1))
        stats = {**motion.stats, "scene_version": 3}
        data, encoding = encode_planned(motion, stats)
        assert encoding == "application/json"
        assert data == encode_trajectory(motion.trajectory(stats))[0]
        assert Trajectory.from_json(data) == motion.trajectory(stats)
        start = motion.q[-1]
    middle = len(motion.t_s) // 2
    nan_q, back_t = motion.q.copy(), motion.t_s.copy()
    nan_q[middle, 1] = math.nan
    back_t[middle] = back_t[middle - 1] - 0.01
    bad = {
        "not finite": dataclasses.replace(motion, q=nan_q),
        "before the previous": dataclasses.replace(motion, t_s=back_t),
        "points of 3 joints": dataclasses.replace(motion, v=motion.v[:, :2]),
    }
    for reason, wrong in bad.items():
        with pytest.raises(MessageError, match=reason):
            encode_planned(wrong, stats)
        with pytest.raises(MessageError):
            wrong.trajectory(stats).to_json()  # the full validation refuses it too
    with pytest.raises(MessageError, match="not finite"):
        encode_planned(motion, {**stats, "x": [1.0, math.inf]})


def _held_to_start_distances(pm, scene, plan) -> None:
    """Never in contact, and each near pair never closer than at the start (within the
    certified 0.7 mm) until it clears its padding."""
    model, geom = reference_geometry(pm.urdf, pm.srdf, scene)
    dense = dense_configurations(model, plan)
    assert first_collision(model, geom, dense) is None
    names = [n["pair"] for n in plan.stats["escape"]["near"]]
    start_d = np.array([n["distance_m"] for n in plan.stats["escape"]["near"]])
    dist = pair_distances(model, geom, dense, names)
    padding = np.array([0.01 if "scene/" in n else 0.005 for n in names])
    for k in range(len(names)):
        cleared = np.flatnonzero(dist[:, k] >= padding[k])
        until = cleared[0] if cleared.size else len(dense)
        assert np.all(dist[:until, k] >= start_d[k] - 8e-4), names[k]


def test_issue_12_arm_powered_up_inside_its_padding_moves_to_a_clear_goal():
    # Close to the paper's Fig. 4c: at q = 0 a casing and a link are 3.3 mm apart, inside the
    # 5 mm padding. (Goals 0.3 rad away on every joint are themselves inside the padding or
    # in contact for this geometry; a clear goal nearby is planned to.)
    pm = model_from_sequence("H1-H4(pivot=90)-L4(port=30)")
    checker = CollisionChecker(pm)
    rng = np.random.default_rng(12)
    goal = next(g for g in (rng.uniform(-0.8, 0.8, 3) for _ in range(2000)) if checker.is_valid(g))
    plan = _plan(pm, checker, np.zeros(3), goal)
    assert np.allclose(plan.points[-1].q, goal)
    if not checker.is_valid(np.zeros(3)):
        assert plan.stats["escape"]["to"] is not None
        _held_to_start_distances(pm, None, plan)


def test_where_no_escape_clears_the_padding_the_near_pairs_are_held_throughout(
    arm3, farm, farm3, monkeypatch
):
    import services.planner.escape as escape

    monkeypatch.setattr(escape, "RADII_RAD", (1e-5,))  # no candidate can clear the padding
    start = _padding_starts(arm3, farm3, 1, seed=41)[0]
    held = farm3.relaxed({k: d - escape.NEAR_SLACK_M for k, d in farm3.near(start)}, 1e-3)
    goal = next(b for _, b in _queries(arm3, farm3, 20, seed=42) if held.motion_valid(start, b))
    plan = _plan(arm3, farm3, start, goal)
    assert plan.stats["escape"]["to"] is None and plan.stats["escape"]["near"]
    _held_to_start_distances(arm3, farm, plan)
