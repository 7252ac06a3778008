"""The plan reply's bytes, checked as the schema checks them, without walking every point.

``Trajectory.to_json`` validates the whole object with jsonschema: for a plan of 100-300
points that is 5-15 ms (measured, ``bench/bench_planner.py --round-trip``), several times the
planning itself. The planner made every point itself from arrays of one shape, so the
points are alike: validating the envelope with the first and the last point against the
schema, the cross-field checks (lengths, times in order) and a number check over all
points, and a refusal of NaN and infinity, accept and refuse exactly what the full
validation would for such a trajectory, in a fraction of the time. orjson writes the JSON
(every double in its shortest exact form) 10-30x faster than ``json.dumps``.

The service goes one step further: :func:`encode_planned` writes the reply from the timed
arrays themselves, with no ``TrajectoryPoint`` made (building them and reading them back
were a quarter of a plan request's time in the service, measured with py-spy).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np
import orjson

from common.fabric.exceptions import MessageError
from common.fabric.messages import JSON_ENCODING, Trajectory
from common.fabric.validation import validate

if TYPE_CHECKING:
    from services.planner.motion import PlannedMotion

__all__ = ["encode_planned", "encode_trajectory"]


def encode_trajectory(trajectory: Trajectory) -> tuple[bytes, str]:
    """``(json bytes, encoding)`` of a planner-made trajectory, for a queryable's reply.

    Raises :class:`MessageError` where ``trajectory.to_json()`` would.
    """
    if trajectory.extra or any(p.extra for p in trajectory.points):
        return trajectory.to_json(), JSON_ENCODING  # not the planner's own shape: full check
    # Record.to_dict walks every value generically (2-7 ms here); the shape is known.
    points: list[dict[str, Any]] = [
        {"t": p.t, "q": list(p.q), "v": list(p.v), "a": list(p.a)} for p in trajectory.points
    ]
    obj: dict[str, Any] = {
        "model_id": trajectory.model_id,
        "joint_names": list(trajectory.joint_names),
        "points": points,
    }
    if trajectory.stats is not None:
        obj["stats"] = dict(trajectory.stats)
    validate(trajectory.SCHEMA, {**obj, "points": points[:1] + points[-1:]})
    values = [v for p in trajectory.points for v in (p.t, *p.q, *p.v, *p.a)]
    if not set(map(type, values)) <= {float, int}:  # a bool is no number
        raise MessageError(f"{trajectory.title()}: a point value is not a number")
    trajectory.check()
    # orjson writes NaN and infinity as null: refuse them first, as json.dumps would.
    if not (np.all(np.isfinite(values)) and _finite(obj.get("stats"))):
        raise MessageError(f"{trajectory.title()}: cannot encode as JSON: a value is not finite")
    # orjson: the shortest repr that reads back to the same double, 10-30x json.dumps.
    return orjson.dumps(obj), JSON_ENCODING


def _finite(value: Any) -> bool:
    if isinstance(value, float):
        return math.isfinite(value)
    if isinstance(value, dict):
        return all(_finite(v) for v in value.values())
    if isinstance(value, list | tuple):
        return all(_finite(v) for v in value)
    return True


def encode_planned(motion: PlannedMotion, stats: dict[str, Any]) -> tuple[bytes, str]:
    """``(json bytes, encoding)`` of ``motion.trajectory(stats)``, made from the arrays:
    the same bytes, refused for the same reasons (non-finite values, times going back,
    rows of the wrong length)."""
    t, q, v, a = motion.t_s, motion.q, motion.v, motion.a
    n, title = len(motion.joint_names), f"trajectory for model {motion.model_id}"
    if t.ndim != 1 or any(x.shape != (t.size, n) for x in (q, v, a)):
        raise MessageError(
            f"{title}: expected {t.size} points of {n} joints, got q {q.shape}, v {v.shape}, "
            f"a {a.shape}"
        )
    if not all(np.isfinite(x).all() for x in (t, q, v, a)) or not _finite(stats):
        raise MessageError(f"{title}: cannot encode as JSON: a value is not finite")
    if t.size > 1 and np.any(np.diff(t) < 0):
        i = int(np.flatnonzero(np.diff(t) < 0)[0]) + 1
        raise MessageError(
            f"{title}: point {i} has t={t[i]} s, before the previous t={t[i - 1]} s "
            "(times must not decrease)"
        )
    points = [
        {"t": ti, "q": qi, "v": vi, "a": ai}
        for ti, qi, vi, ai in zip(t.tolist(), q.tolist(), v.tolist(), a.tolist(), strict=True)
    ]
    obj: dict[str, Any] = {
        "model_id": motion.model_id,
        "joint_names": list(motion.joint_names),
        "points": points,
        "stats": stats,
    }
    validate(Trajectory.SCHEMA, {**obj, "points": points[:1] + points[-1:]})
    return orjson.dumps(obj), JSON_ENCODING
