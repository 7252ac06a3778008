"""The task's targets from a scene file: named positions, optionally with an orientation.

A scene target is ``{"name": ..., "position": [x, y, z]}`` (docs/scene.md); for a 6-DoF
design it may add ``"orientation": [x, y, z, w]``, the tool's orientation as a unit
quaternion, which makes it a full pose target.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pinocchio as pin

from common.fabric.exceptions import MessageError
from common.fabric.messages import Scene
from common.model.scene import scene_targets
from design.evaluate import Target

__all__ = ["task_targets"]


def task_targets(scene: Scene, names: Sequence[str] | None = None) -> tuple[Target, ...]:
    """The named targets in the order given (default: the scene's order)."""
    positions = scene_targets(scene)
    if not positions:
        raise MessageError('the scene has no targets: add a "targets" list (docs/scene.md)')
    raw = {t["name"]: t for t in scene.extra.get("targets", [])}
    chosen = list(positions) if names is None else list(names)
    unknown = [n for n in chosen if n not in positions]
    if unknown or not chosen:
        raise MessageError(
            f"targets {unknown or chosen!r} are not in the scene: "
            f"expected names from {list(positions)}"
        )
    out = []
    for name in dict.fromkeys(chosen):
        rotation = None
        if (quat := raw[name].get("orientation")) is not None:
            q = np.asarray(quat, dtype=float)
            if q.shape != (4,) or not np.all(np.isfinite(q)) or np.linalg.norm(q) < 1e-9:
                raise MessageError(
                    f"target {name!r}: orientation must be a quaternion [x, y, z, w], got {quat!r}"
                )
            x, y, z, w = q / np.linalg.norm(q)
            rotation = pin.Quaternion(w, x, y, z).matrix()
        out.append(Target(name, positions[name], rotation))
    return tuple(out)
