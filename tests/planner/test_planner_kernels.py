"""The planner's compiled and vectorized kernels against the library calls they replace.

Batched RNEA against ``pin.rnea``, the array evaluation of a ruckig trajectory against
``Trajectory.at_time``, and the separating-axis distance bounds against coal's distances.
"""

from __future__ import annotations

import coal
import numpy as np
import pinocchio as pin
import pytest
from ruckig import InputParameter, Result, Ruckig, Synchronization, Trajectory

from common.model.algorithm.batch import batch_rnea, chain_arrays
from common.model.scene import farm_cell_scene
from services.planner.bounds import separation
from services.planner.collision import TIGHT_BELOW_M, CollisionChecker
from services.planner.model import model_from_sequence
from services.planner.timing import _evaluate, payload_model

ARMS = ("H1-L3(pivot=90,port=45)-L1", "H1-H4-H4-L1-L4-L2", "H1-H4(pivot=90)-H4(port=90)-L1-L2")


@pytest.mark.parametrize("sequence", ARMS)
@pytest.mark.parametrize("payload_kg", [0.0, 0.7])
def test_batch_rnea_is_pinocchios_rnea(sequence: str, payload_kg: float) -> None:
    model = payload_model(model_from_sequence(sequence), payload_kg)
    rng = np.random.default_rng(7)
    q = rng.uniform(-3.0, 3.0, (300, model.nq))
    v = rng.uniform(-2.0, 2.0, (300, model.nq))
    a = rng.uniform(-6.0, 6.0, (300, model.nq))
    data = model.createData()
    expected = np.array([pin.rnea(model, data, q[i], v[i], a[i]) for i in range(len(q))])
    got = batch_rnea(chain_arrays(model), q, v, a)
    assert got.shape == expected.shape
    assert np.max(np.abs(got - expected)) < 1e-9
    # gravity alone, as the timing's torque scaling uses it
    zero = np.zeros_like(v)
    gravity = np.array([pin.computeGeneralizedGravity(model, data, q[i]) for i in range(len(q))])
    assert np.max(np.abs(batch_rnea(chain_arrays(model), q, zero, zero) - gravity)) < 1e-9


def test_batch_rnea_refuses_a_model_that_is_not_a_revolute_z_chain() -> None:
    model = pin.buildSampleModelManipulator()
    with pytest.raises(ValueError, match="revolute-z") as caught:
        chain_arrays(model)
    assert model.joints[1].shortname() in str(caught.value)


def _segment(rng: np.random.Generator, n: int) -> Trajectory:
    inp = InputParameter(n)
    inp.current_position = rng.uniform(-2, 2, n).tolist()
    inp.current_velocity = rng.uniform(-0.5, 0.5, n).tolist()
    inp.current_acceleration = [0.0] * n
    inp.target_position = rng.uniform(-2, 2, n).tolist()
    inp.target_velocity = rng.uniform(-0.5, 0.5, n).tolist()
    inp.target_acceleration = [0.0] * n
    inp.max_velocity = rng.uniform(0.8, 1.5, n).tolist()
    inp.max_acceleration = rng.uniform(2.0, 5.0, n).tolist()
    inp.max_jerk = rng.uniform(10.0, 40.0, n).tolist()
    inp.synchronization = Synchronization.Phase
    traj = Trajectory(n)
    assert Ruckig(n).calculate(inp, traj) in (Result.Working, Result.Finished)
    return traj


@pytest.mark.parametrize("n", [3, 6])
def test_array_evaluation_of_a_ruckig_trajectory_is_at_time(n: int) -> None:
    rng = np.random.default_rng(n)
    for _ in range(40):
        traj = _segment(rng, n)
        # the ends, every phase boundary, and past the end (held acceleration)
        boundaries = np.cumsum(traj.profiles[0][0].t)
        times = np.concatenate(
            [
                [0.0, traj.duration, traj.duration + 0.05],
                boundaries,
                rng.uniform(0, traj.duration, 50),
            ]
        )
        q, v, a = _evaluate(traj, times)
        expected = np.array([traj.at_time(float(t)) for t in times])
        assert np.max(np.abs(q - expected[:, 0])) < 1e-12
        assert np.max(np.abs(v - expected[:, 1])) < 1e-12
        assert np.max(np.abs(a - expected[:, 2])) < 1e-12


def _shape(kind: int, rng: np.random.Generator) -> tuple[coal.CollisionGeometry, np.ndarray]:
    if kind == 0:
        half = rng.uniform(0.005, 0.2, 3)
        return coal.Box(*(2 * half)), half
    if kind == 1:
        radius, half_length = rng.uniform(0.01, 0.1), rng.uniform(0.005, 0.2)
        return coal.Cylinder(radius, 2 * half_length), np.array([radius, half_length, 0.0])
    radius = rng.uniform(0.01, 0.1)
    return coal.Sphere(radius), np.array([radius, 0.0, 0.0])


def test_separating_axis_bounds_never_exceed_coal_and_are_exact_face_to_face() -> None:
    rng = np.random.default_rng(11)
    request, result = coal.DistanceRequest(), coal.DistanceResult()
    scratch = np.empty(3)
    checked = 0
    for _ in range(3000):
        ka, kb = rng.integers(0, 3, 2)
        (ga, sa), (gb, sb) = _shape(int(ka), rng), _shape(int(kb), rng)
        ra, rb = pin.SE3.Random().rotation, pin.SE3.Random().rotation
        pa, pb = rng.uniform(-0.3, 0.3, 3), rng.uniform(-0.3, 0.3, 3)
        result.clear()
        coal.distance(ga, coal.Transform3s(ra, pa), gb, coal.Transform3s(rb, pb), request, result)
        exact = result.min_distance
        bound = separation(int(ka), ra, pa, sa, int(kb), rb, pb, sb, scratch)
        if exact > 0:  # coal's penetration depth is no distance
            assert bound <= exact + 1e-9, (ka, kb, bound, exact)
            checked += 1
    assert checked > 1000
    # Two boxes face to face (the nearest features of most near contacts): exact.
    eye = np.eye(3)
    for gap in (0.001, 0.01, 0.05):
        half_a, half_b = np.array([0.05, 0.1, 0.02]), np.array([0.2, 0.3, 0.01])
        pa = np.array([0.01, 0.02, half_a[2] + half_b[2] + gap])
        bound = separation(0, eye, pa, half_a, 0, eye, np.zeros(3), half_b, scratch)
        assert abs(bound - gap) < 1e-12


@pytest.mark.parametrize("sequence", ARMS[:2])
def test_near_pairs_get_bounds_close_to_coal(sequence: str) -> None:
    """Below ``TIGHT_BELOW_M`` a pair's bound is within a few millimetres of the exact
    margin (the spheres alone are 10-40 mm off for the arms' plates): that is what spares
    most exact distance calls."""
    pm = model_from_sequence(sequence)
    checker = CollisionChecker(pm, farm_cell_scene())
    rng = np.random.default_rng(5)
    gaps = []
    for q in rng.uniform(pm.limits.lower_rad, pm.limits.upper_rad, (150, pm.nq)):
        bounds = checker._lower_bounds(q)
        pin.updateGeometryPlacements(checker.model, checker.data, checker.geom, checker.gdata, q)
        for k in np.flatnonzero(bounds < TIGHT_BELOW_M):
            exact = checker._exact_margin(int(k))
            if exact > 0:
                assert bounds[k] <= exact + 1e-9
                if exact < TIGHT_BELOW_M:
                    gaps.append(exact - bounds[k])
    assert len(gaps) > 30
    assert np.median(gaps) < 0.004
