"""Independent checks of planner output, for the planner tests.

Nothing here uses the planner's own collision code: the geometry is rebuilt from the URDF,
the SRDF (through pinocchio's own reader) and the scene's obstacles, and the trajectory is
re-sampled by cubic Hermite interpolation of its points, so finely that the tool and every
link frame move at most 1 mm between checks.
"""

from __future__ import annotations

import coal
import numpy as np
import pinocchio as pin

from common.fabric.messages import Scene, Trajectory


def reference_geometry(
    urdf: str, srdf: str, scene: Scene | None
) -> tuple[pin.Model, pin.GeometryModel]:
    model = pin.buildModelFromXML(urdf)
    geom = pin.buildGeomFromUrdfString(model, urdf, pin.GeometryType.COLLISION)
    geom.addAllCollisionPairs()
    pin.removeCollisionPairsFromXML(model, geom, srdf)
    n_robot = geom.ngeoms
    for ob in scene.obstacles if scene is not None else ():
        if ob.shape == "box":
            assert ob.size is not None
            shape = coal.Box(*ob.size)
        elif ob.shape == "cylinder":
            shape = coal.Cylinder(ob.radius, ob.length)
        else:
            shape = coal.Sphere(ob.radius)
        x, y, z, w = ob.pose.orientation
        placement = pin.SE3(
            pin.Quaternion(w, x, y, z).normalized().matrix(), np.array(ob.pose.position)
        )
        index = geom.addGeometryObject(pin.GeometryObject(ob.name, 0, 0, placement, shape))
        for g in range(n_robot):
            geom.addCollisionPair(pin.CollisionPair(g, index))
    return model, geom


def dense_configurations(
    model: pin.Model, trajectory: Trajectory, step_m: float = 1e-3, step_rad: float = 0.01
) -> np.ndarray:
    """Hermite-interpolated configurations of a trajectory, so dense that between two of
    them the tool and every link frame move at most ``step_m`` and no joint more than
    ``step_rad`` (parts turning about their own axis)."""
    data = model.createData()

    def frames_at(q: np.ndarray) -> np.ndarray:
        pin.framesForwardKinematics(model, data, q)
        return np.array([m.translation for m in data.oMf])

    out = [np.array(trajectory.points[0].q)]
    for p0, p1 in zip(trajectory.points[:-1], trajectory.points[1:], strict=True):
        h = p1.t - p0.t
        q0, q1 = np.array(p0.q), np.array(p1.q)
        m0, m1 = np.array(p0.v) * h, np.array(p1.v) * h
        n = 2
        while True:  # refine until every tool step is short enough
            s = np.linspace(0.0, 1.0, n + 1)[:, None]
            h00, h10 = 2 * s**3 - 3 * s**2 + 1, s**3 - 2 * s**2 + s
            h01, h11 = -2 * s**3 + 3 * s**2, s**3 - s**2
            qs = h00 * q0 + h10 * m0 + h01 * q1 + h11 * m1
            frames = np.array([frames_at(q) for q in qs])
            moved = np.max(np.linalg.norm(np.diff(frames, axis=0), axis=2))
            if moved <= step_m and np.max(np.abs(np.diff(qs, axis=0))) <= step_rad:
                break
            n *= 2
        out.extend(qs[1:])
    return np.array(out)


def first_collision(
    model: pin.Model, geom: pin.GeometryModel, configurations: np.ndarray
) -> tuple[int, str] | None:
    """(index, pair names) of the first configuration in collision, else None."""
    data, gdata = model.createData(), pin.GeometryData(geom)
    for i, q in enumerate(configurations):
        if pin.computeCollisions(model, data, geom, gdata, q, True):
            for k, result in enumerate(gdata.collisionResults):
                if result.isCollision():
                    cp = geom.collisionPairs[k]
                    names = (
                        geom.geometryObjects[cp.first].name,
                        geom.geometryObjects[cp.second].name,
                    )
                    return i, " - ".join(names)
    return None


def pair_distances(
    model: pin.Model, geom: pin.GeometryModel, configurations: np.ndarray, pairs: list[str]
) -> np.ndarray:
    """Exact distances (configurations, pairs), m, of geometry pairs named ``"a - b"`` (the
    planner's names: obstacles as ``scene/NAME``), with coal on the reference geometry."""
    index = {g.name: i for i, g in enumerate(geom.geometryObjects)}
    ids = []
    for pair in pairs:
        a, b = (name.removeprefix("scene/") for name in pair.split(" - "))
        ids.append((index[a], index[b]))
    data, gdata = model.createData(), pin.GeometryData(geom)
    out = np.empty((len(configurations), len(pairs)))
    request = coal.DistanceRequest()
    for i, q in enumerate(configurations):
        pin.forwardKinematics(model, data, q)
        pin.updateGeometryPlacements(model, data, geom, gdata)
        placements = [coal.Transform3s(m.rotation, m.translation) for m in gdata.oMg]
        for k, (a, b) in enumerate(ids):
            result = coal.DistanceResult()
            coal.distance(
                geom.geometryObjects[a].geometry,
                placements[a],
                geom.geometryObjects[b].geometry,
                placements[b],
                request,
                result,
            )
            out[i, k] = result.min_distance
    return out
