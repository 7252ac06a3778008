"""moirs design (issue 16): optimality against brute force, the farm cell, infeasible tasks,
determinism, and (slow) the winner plugged into a running system and planned for."""

from __future__ import annotations

import itertools
import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from common.fabric.exceptions import MessageError
from common.fabric.messages import Scene
from common.model.assembly import rule_violations
from common.model.catalogue import default_catalogue
from common.model.scene import farm_cell_scene, scene_targets
from common.model.sequence import Sequence, Unit, format_sequence, parse_sequence
from common.model.urdf import sequence_to_urdf
from design.enumerate import candidates, class_size, classes, module_count, sequence_mass_kg
from design.evaluate import Target, Task, evaluate, tour
from design.inventory import InventoryError, parse_inventory, twist_choices
from design.report import report_dict, report_text
from design.search import SearchOptions, parse_objective, search
from services.planner.collision import CollisionChecker
from services.planner.model import load_model

PIVOTS, PORTS = (0.0, 90.0), (0.0, 90.0)
SMALL = "H:1,L:2,links:1"


def _open_scene(
    targets: list[tuple[str, list[float]]], obstacles: list[dict] | None = None
) -> Scene:
    return Scene.from_dict(
        {
            "frame": "base_link",
            "obstacles": list(obstacles or []),
            "targets": [{"name": n, "position": p} for n, p in targets],
        }
    )


def _fk(sequence: str, q: list[float]) -> list[float]:
    model = pin.buildModelFromXML(sequence_to_urdf(parse_sequence(sequence)))
    data = model.createData()
    pin.framesForwardKinematics(model, data, np.array(q))
    return data.oMf[model.getFrameId("tool")].translation.round(5).tolist()


@pytest.fixture(scope="module")
def small_task() -> Task:
    # A point that an H-L arm with a link reaches, and other arms as well.
    targets = [("a", _fk("H1-L3(pivot=90)", [0.6, 1.4]))]
    scene = _open_scene(targets)
    return Task(scene, tuple(Target(n, np.array(p)) for n, p in targets))


@pytest.fixture(scope="module")
def reference(small_task: Task) -> list[dict]:
    """Every feasible assembly's cost terms, straight from the rules, no pruning at all."""
    return _brute_force(small_task, SMALL)


def _ranked(reference: list[dict], objective: tuple[str, ...]) -> list[tuple]:
    return sorted(set(_canonical((*(r[o] for o in objective), r["sequence"])) for r in reference))


def _brute_force(task: Task, inventory: str) -> list[dict]:
    inv = parse_inventory(inventory)
    cat = default_catalogue()
    keys = []
    for n in range(1, sum(inv.joints.values()) + 1):
        for kinds in itertools.product(sorted(inv.joints), repeat=n):
            if any(kinds.count(k) > inv.joints[k] for k in inv.joints):
                continue
            for types in itertools.product((1, 2, 3, 4), repeat=n):
                if sum(t >= 3 for t in types) > inv.links:
                    continue
                per_unit = [
                    [Unit(k, t, pv, pt) for pv in PIVOTS for pt in (PORTS if t >= 3 else (0.0,))]
                    for k, t in zip(kinds, types, strict=True)
                ]
                for units in itertools.product(*per_unit):
                    seq = Sequence(tuple(units))
                    if rule_violations(seq, cat):
                        continue
                    ev = evaluate(seq, task, fail_fast=True)  # the same verdict, sooner
                    if not ev.feasible:
                        continue
                    duration = tour(ev, task).duration_s
                    if duration is None:
                        continue
                    keys.append(
                        {
                            "modules": module_count(seq),
                            "mass": round(sequence_mass_kg(seq), 9),
                            "duration": duration,
                            "sequence": format_sequence(seq),
                        }
                    )
    return keys


@pytest.fixture(scope="module")
def small_result(small_task: Task):
    options = SearchOptions(
        top=3, workers=2, choices=twist_choices(pivots_deg=PIVOTS, ports_deg=PORTS)
    )
    return search(small_task, parse_inventory(SMALL), options)


def _canonical(key: tuple) -> tuple:
    """The last unit's port turns the tool about its own point: invisible to a position task."""
    seq = parse_sequence(key[-1])
    last = seq.units[-1]
    units = (*seq.units[:-1], Unit(last.kind, last.k, last.pivot_deg, 0.0))
    return (*key[:-1], format_sequence(Sequence(units)))


def test_search_is_optimal_on_a_small_inventory(small_result, reference) -> None:
    ranked = _ranked(reference, parse_objective("modules"))
    assert len(ranked) >= 3, "the reference finds several feasible arms, or the test proves little"
    # Gap 0, and the same top 3 in the same order.
    assert [r.key for r in small_result.ranked] == ranked[:3]


def test_duration_first_objective_is_optimal_too(small_task: Task, reference) -> None:
    objective = parse_objective("duration")
    assert objective == ("duration", "modules", "mass")
    ranked = _ranked(reference, objective)
    options = SearchOptions(
        top=1,
        workers=1,
        objective=objective,
        choices=twist_choices(pivots_deg=PIVOTS, ports_deg=PORTS),
    )
    result = search(small_task, parse_inventory(SMALL), options)
    assert result.ranked[0].key == ranked[0]


def test_same_seed_same_answer_for_any_worker_count(small_task: Task, small_result) -> None:
    options = SearchOptions(
        top=3, workers=1, choices=twist_choices(pivots_deg=PIVOTS, ports_deg=PORTS)
    )
    again = search(small_task, parse_inventory(SMALL), options)
    assert [r.key for r in again.ranked] == [r.key for r in small_result.ranked]
    assert [r.evaluation.targets for r in again.ranked] == [
        r.evaluation.targets for r in small_result.ranked
    ]


@pytest.fixture(scope="module")
def farm() -> tuple[Task, object]:
    scene = farm_cell_scene()
    task = Task(scene, tuple(Target(n, p) for n, p in scene_targets(scene).items()))
    # A smaller GA budget than the default: any feasible winner makes the point here.
    options = SearchOptions(top=1, budget=800)
    return task, search(task, parse_inventory("H:1,L:2,links:1"), options)


def test_farm_cell_winner_reaches_every_plant(farm) -> None:
    task, result = farm
    assert result.feasible
    best = result.ranked[0]
    seq = parse_sequence(best.evaluation.sequence)
    assert rule_violations(seq) == []
    # Checked here independently of the search: FK, limits, collision in the cell.
    pm = load_model(sequence_to_urdf(seq), "check")
    checker = CollisionChecker(pm, task.scene)
    plants = scene_targets(task.scene)
    assert [t.name for t in best.evaluation.targets] == list(plants)
    for t in best.evaluation.targets:
        q = np.array(t.q_rad)
        assert (
            np.linalg.norm(np.array(_fk(best.evaluation.sequence, q.tolist())) - plants[t.name])
            < 2e-4
        )
        assert checker.is_valid(q), t.name
    assert checker.is_valid(np.zeros(pm.nq))  # the simulated arm powers up at home
    # The mass ranked is the model's (every body, the base-fixed parts included).
    masses = [pm.model.inertias[j].mass for j in range(pm.model.njoints)]
    assert best.evaluation.mass_kg == pytest.approx(sum(masses), rel=1e-12)
    assert best.tour.duration_s is not None and best.tour.duration_s > 0
    assert len(best.tour.legs_s) == 4
    doc = report_dict(result, task, "H:1,L:2,links:1", "farm_cell")
    assert doc["ranked"][0]["torque"]["worst_margin_nominal"] > 0
    assert best.evaluation.sequence in report_text(doc)


def test_infeasible_task_names_the_missed_targets() -> None:
    inside = _fk("H1-L3(pivot=90)", [-2.0, 1.2])  # reachable, but a crate stands round it
    box = {
        "name": "crate",
        "shape": "box",
        "pose": {"position": inside},
        "size": [0.08, 0.08, 0.08],
    }
    targets = [
        ("near", _fk("H1-L3(pivot=90)", [0.6, 1.4])),
        ("far", [2.0, 0.0, 0.3]),
        ("in_crate", inside),
    ]
    scene = _open_scene(targets, [box])
    task = Task(scene, tuple(Target(n, np.array(p, dtype=float)) for n, p in targets))
    options = SearchOptions(workers=1, choices=twist_choices(pivots_deg=PIVOTS, ports_deg=PORTS))
    result = search(task, parse_inventory("H:1,L:1,links:1"), options)
    assert not result.feasible and result.best_infeasible is not None
    by_name = {t.name: t for t in result.best_infeasible.targets}
    assert by_name["near"].reached
    assert by_name["far"].reason == "out of reach"
    assert by_name["far"].by > 1000  # mm: 2 m away, the arm is well under 1 m long
    assert by_name["in_crate"].reason == "in collision"
    text = report_text(report_dict(result, task, "H:1,L:1,links:1", "test"))
    assert "far: out of reach by" in text and "in_crate: in collision" in text


def test_inventory_and_objective_errors_name_the_bad_value() -> None:
    inv = parse_inventory("H:3, L:2,links:1,twists:2")
    assert dict(inv.joints) == {"H": 3, "L": 2} and inv.links == 1 and inv.twists == 2
    for bad, word in (
        ("H:3,X:2", "'X'"),
        ("H:x", "'x'"),
        ("H:1,H:2", "twice"),
        ("links:2", "no joint"),
    ):
        with pytest.raises(InventoryError, match=word):
            parse_inventory(bad)
    with pytest.raises(InventoryError, match="speed"):
        parse_objective("speed")
    with pytest.raises(InventoryError, match="custom-twists"):
        twist_choices(pivots_deg=[45, 50])
    # The rules make the classes: never L before H, at most epsilon of a kind.
    for cls in classes(parse_inventory("H:4,L:4,links:2")):
        assert cls.kinds.count("H") <= 3 and cls.kinds.count("L") <= 3
        assert list(cls.kinds) == sorted(cls.kinds)
        assert rule_violations(Sequence(tuple(Unit(k, 1) for k in cls.kinds))) == []


@pytest.mark.parametrize("cap", [None, 0, 1, 2])
def test_candidates_keep_the_rules_the_twist_cap_and_the_count(cap: int | None) -> None:
    choices = twist_choices(pivots_deg=[0, 45, 90], ports_deg=[0, 30])
    for cls in classes(parse_inventory("H:1,L:2,links:2")):
        arms = list(candidates(cls, choices, twists=cap))
        assert len(arms) == class_size(cls, choices, twists=cap)
        assert len(set(map(format_sequence, arms))) == len(arms)
        for arm in arms:
            assert rule_violations(arm) == []
            assert module_count(arm) == cls.modules
            assert sequence_mass_kg(arm) == pytest.approx(cls.mass_kg)
            assert arm.units[-1].port_deg == 0  # invisible to position targets
            if cap is not None:
                assert sum(bool(u.pivot_deg or u.port_deg) for u in arm.units) <= cap


@pytest.mark.slow
def test_plug_the_winner_and_plan_the_tour(tmp_path: Path) -> None:
    from moirs.harness import UpProcess

    with UpProcess(tmp_path, only=("sim", "discovery", "modelgen", "planner")) as up:
        up.wait_info(lambda i: i.get("dof") == 3, timeout_s=60)
        out = subprocess.run(
            [
                sys.executable,
                "-m",
                "moirs",
                "design",
                "--scene",
                "farm_cell",
                "--inventory",
                "H:1,L:2,links:1",
                "--top",
                "1",
                "--budget",
                "800",
                "--plug",
                "--json",
                "--connect",
                up.endpoint,
            ],
            capture_output=True,
            text=True,
            timeout=240,
        )
        assert out.returncode == 0, out.stderr
        doc = json.loads(out.stdout)
        winner = doc["ranked"][0]["sequence"]
        assert doc["plugged"]["sequence"] == winner
        info = up.wait_info(lambda i: i.get("sequence") == winner, timeout_s=30)
        for plant in ("plant_1", "plant_2", "plant_3", "plant_4"):
            plan = subprocess.run(
                [
                    sys.executable,
                    "-m",
                    "moirs",
                    "plan",
                    "--scene",
                    "farm_cell",
                    "--target",
                    plant,
                    "--model-id",
                    info["model_id"],
                    "--start",  # home, where the plugged modules power up
                    ",".join(["0"] * info["dof"]),
                    "--json",
                    "--connect",
                    up.endpoint,
                    "--wait",
                    "30",
                ],
                capture_output=True,
                text=True,
                timeout=90,
            )
            assert plan.returncode == 0, f"{plant}: {plan.stderr}"
            reply = json.loads(plan.stdout)
            assert reply["model_id"] == info["model_id"]
            assert np.allclose(
                _fk(winner, reply["points"][-1]["q"]),
                scene_targets(farm_cell_scene())[plant],
                atol=2e-4,
            )


def _design(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "moirs", "design", *args],
        capture_output=True,
        text=True,
        timeout=120,
    )


def test_cli_reports_an_infeasible_shelf_and_refuses_bad_arguments(
    capsys: pytest.CaptureFixture[str],
) -> None:
    # One H module alone cannot reach the plants: exit 4 (no solution), the misses named.
    out = _design("--scene", "farm_cell", "--inventory", "H:1", "--json", "--workers", "1")
    assert out.returncode == 4, out.stderr
    # piped, it still says what it does: plain lines, no bar
    assert "moirs design: searching the assemblies of H:1" in out.stderr
    assert "candidates" in out.stderr and "\r" not in out.stderr
    assert re.search(r"moirs design: \d+ arms evaluated in [\d.]+ s", out.stderr), out.stderr
    doc = json.loads(out.stdout)
    assert doc["feasible"] is False and doc["ranked"] == []
    missed = {t["name"]: t for t in doc["best_infeasible"]["targets"]}
    assert set(missed) == {"plant_1", "plant_2", "plant_3", "plant_4"}
    assert all(t["reason"] == "out of reach" and t["by"] > 0 for t in missed.values())
    for bad, word in (
        (["--inventory", "H:x"], "'x'"),
        (["--inventory", "H:1", "--targets", "plant_9"], "plant_9"),
        (["--inventory", "H:1", "--objective", "speed"], "speed"),
        (["--inventory", "H:1", "--pivots", "50"], "custom-twists"),
        (["--inventory", "H:1", "--top", "0"], "--top"),
        (["--inventory", "H:1", "--payload", "-1"], "payload"),
        (["--inventory", "H:1", "--base", "1,2"], "--base"),
    ):
        status, err = _main(["design", "--scene", "farm_cell", *bad], capsys)
        assert status == 2, (bad, err)
        assert word in err and len(err.strip().splitlines()) == 1, err


def _main(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str]:
    from moirs.cli import main

    try:
        status = main(argv)
    except SystemExit as exc:  # argparse's own errors
        status = int(exc.code or 0)
    return status, capsys.readouterr().err


def test_custom_twists_leave_the_grid_and_say_so() -> None:
    custom = twist_choices(custom=True)
    assert 7.5 in custom.pivots_deg and -90.0 in custom.pivots_deg and 45.0 in custom.ports_deg
    grid = twist_choices()
    assert set(grid.pivots_deg) == {-45.0, -30.0, -15.0, 0.0, 15.0, 30.0, 45.0, 60.0, 75.0, 90.0}
    assert set(grid.ports_deg) == {30.0 * i for i in range(12)}
    # The paper's farm arm, as a custom design, is reported with its off-grid port.
    scene = farm_cell_scene()
    task = Task(scene, tuple(Target(n, p) for n, p in scene_targets(scene).items()))
    ev = evaluate(parse_sequence("H1-L3(pivot=90,port=45)-L1"), task)
    assert ev.feasible
    from design.report import _arm

    warnings = _arm(ev, task)["grid_warnings"]
    assert len(warnings) == 1 and "port=45" in warnings[0]


def test_over_torque_and_pose_targets() -> None:
    scene = farm_cell_scene()
    plants = tuple(Target(n, p) for n, p in scene_targets(scene).items())
    arm = parse_sequence("H2-L2(pivot=75)-L4(pivot=-45)")
    assert evaluate(arm, Task(scene, plants)).feasible
    # 3 kg at the tool: more than the L joints' 3.6 N m hold at some plants.
    heavy = evaluate(arm, Task(scene, plants, payload_kg=3.0))
    assert not heavy.feasible
    over = [t for t in heavy.targets if t.reason == "over torque"]
    assert over and all(t.reason in (None, "over torque") for t in heavy.targets)
    assert all(t.by > 0 and t.by_unit == "N m" for t in over)
    # A full pose: reachable by a 6-joint arm at a pose of its own, refused for 3 joints.
    six = "H1-H3(pivot=90)-H1-L3(pivot=90)-L1(pivot=90)-L1(pivot=90)"
    model = pin.buildModelFromXML(sequence_to_urdf(parse_sequence(six)))
    data = model.createData()
    pin.framesForwardKinematics(model, data, np.array([0.3, -0.4, 0.9, 0.2, -0.6, 0.4]))
    tool = data.oMf[model.getFrameId("tool")]
    pose = Target("pose", tool.translation.copy(), tool.rotation.copy())
    open_space = _open_scene([("pose", tool.translation.tolist())])
    ev = evaluate(parse_sequence(six), Task(open_space, (pose,)))
    assert ev.feasible, ev.targets
    pin.framesForwardKinematics(model, data, np.array(ev.targets[0].q_rad))
    reached = data.oMf[model.getFrameId("tool")]
    assert np.linalg.norm(reached.translation - tool.translation) < 2e-4
    assert np.linalg.norm(pin.log3(reached.rotation.T @ tool.rotation)) < 2e-3
    short = evaluate(arm, Task(open_space, (pose,)))
    assert short.targets[0].reason == "out of reach" and "6 joints" in short.targets[0].detail


def test_a_scene_in_a_cell_frame_comes_into_the_base_frame() -> None:
    """Seeded base poses: every obstacle and target, taken back out of the base frame, is
    where the cell put it; an upright base keeps the obstacles' tilt."""
    from design.task import base_pose, scene_in_base

    rng = np.random.default_rng(16)
    for _ in range(20):
        world = {
            "frame": "cell",
            "obstacles": [
                {"name": "box", "shape": "box", "size": [0.1, 0.2, 0.3],
                 "pose": {"position": rng.uniform(-1, 1, 3).tolist(),
                          "orientation": (lambda q: (q / np.linalg.norm(q)).tolist())(rng.normal(size=4))}},
            ],
            "targets": [{"name": "t", "position": rng.uniform(-1, 1, 3).tolist(),
                         "orientation": [0.0, 0.0, 0.0, 1.0]}],
        }  # fmt: skip
        values = [*rng.uniform(-2, 2, 3).tolist(), float(rng.uniform(-180, 180))]
        base = base_pose(values)
        moved = scene_in_base(Scene.from_dict(world), base)
        moved = Scene.from_dict(json.loads(moved.to_json()))  # still a valid scene message
        for before, after in zip(Scene.from_dict(world).obstacles, moved.obstacles, strict=True):
            x, y, z, w = before.pose.orientation
            want = pin.SE3(
                pin.Quaternion(w, x, y, z).normalized().matrix(), np.array(before.pose.position)
            )
            x, y, z, w = after.pose.orientation
            got = base.act(
                pin.SE3(pin.Quaternion(w, x, y, z).matrix(), np.array(after.pose.position))
            )
            assert np.allclose(got.homogeneous, want.homogeneous, atol=1e-9)
        target = moved.extra["targets"][0]
        assert np.allclose(base.act(np.array(target["position"])), world["targets"][0]["position"])
        assert np.isclose(np.linalg.norm(target["orientation"]), 1.0)
    with pytest.raises(MessageError, match="--base"):
        base_pose([0.0, float("nan"), 0.0])


def test_a_moved_base_designs_the_same_arm(small_task: Task, small_result) -> None:
    """The cell moved around the arm, and the base moved with it: the same ranking."""
    from design.task import base_pose, scene_in_base, task_targets

    base = base_pose([0.7, -0.4, 0.25, 35.0])
    world = json.loads(small_task.scene.to_json())
    for t in world["targets"]:
        t["position"] = base.act(np.array(t["position"])).tolist()
    scene = scene_in_base(Scene.from_dict(world), base)
    task = Task(scene, task_targets(scene))
    options = SearchOptions(
        top=3, workers=2, choices=twist_choices(pivots_deg=PIVOTS, ports_deg=PORTS)
    )
    moved = search(task, parse_inventory(SMALL), options)
    assert [r.key[-1] for r in moved.ranked] == [r.key[-1] for r in small_result.ranked]
