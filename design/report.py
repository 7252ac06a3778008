"""The result of a search as a JSON document and as text (``moirs design`` prints either).

Each ranked arm: its cost terms, the targets it reaches collision-free with their joint
solutions, its tour (legs, s) and its worst static torque margin at the payload over all
poses (:func:`common.model.algorithm.margins.torque_margins`, computed for the ranked arms only). An
infeasible task reports the best arm found and, for each target it misses, why and by how
much.
"""

from __future__ import annotations

import math
from typing import Any

from common.model.assembly import grid_warnings
from common.model.robot import build_robot
from common.model.sequence import parse_sequence
from design.evaluate import Evaluation, TargetResult, Task
from design.search import SearchResult

__all__ = ["report_dict", "report_text"]


def _margin(sequence: str, task: Task) -> dict[str, Any]:
    from common.model.algorithm.margins import torque_margins

    robot = build_robot(
        parse_sequence(sequence, task.catalogue), catalogue=task.catalogue, geometry=False
    )
    margins = torque_margins(robot, task.payload_kg)
    payload = math.nan if margins.max_payload_kg is None else margins.max_payload_kg
    worst = min(margins.joints, key=lambda j: j.margin_nominal)
    return {
        "worst_margin_nominal": round(worst.margin_nominal, 4),
        "joint": worst.joint,
        "worst_torque_nm": round(worst.worst_torque_nm, 4),
        "nominal_nm": worst.nominal_nm,
        # As model/info says it: null when unbounded (or over nominal even without payload).
        "max_payload_kg": None if not math.isfinite(payload) else round(payload, 4),
        "max_payload_unbounded": payload == math.inf,
    }


def _target(t: TargetResult) -> dict[str, Any]:
    out: dict[str, Any] = {"name": t.name, "reached": t.reached}
    if t.q_rad is not None:
        out["q_rad"] = [round(v, 6) for v in t.q_rad]
    if not t.reached:
        out.update(reason=t.reason, by=round(t.by, 3), by_unit=t.by_unit, detail=t.detail)
    return out


def _arm(ev: Evaluation, task: Task) -> dict[str, Any]:
    seq = parse_sequence(ev.sequence, task.catalogue)
    return {
        "sequence": ev.sequence,
        "modules": ev.modules,
        "joints": seq.dof,
        "mass_kg": round(ev.mass_kg, 4),
        "targets": [_target(t) for t in ev.targets],
        "home_ok": ev.home_ok,
        **({"home_detail": ev.home_detail} if not ev.home_ok else {}),
        "torque": _margin(ev.sequence, task),
        "grid_warnings": [str(w) for w in grid_warnings(seq, task.catalogue)],
    }


def report_dict(
    result: SearchResult, task: Task, inventory: str, scene_name: str
) -> dict[str, Any]:
    ranked = []
    for rank, r in enumerate(result.ranked, start=1):
        arm = _arm(r.evaluation, task)
        arm.update(
            rank=rank,
            duration_s=round(r.tour.duration_s or 0.0, 4),
            legs_s=[round(x, 4) for x in r.tour.legs_s],
        )
        ranked.append(arm)
    stats = dict(result.stats)
    rate = stats["evaluated"] / stats["evaluate_s"] if stats["evaluate_s"] else 0.0
    stats["evaluated_per_s_per_worker"] = round(rate, 1)
    return {
        "scene": scene_name,
        "inventory": inventory,
        "targets": [t.name for t in task.targets],
        "payload_kg": task.payload_kg,
        "seed": task.seed,
        "feasible": result.feasible,
        "ranked": ranked,
        "best_infeasible": None
        if result.best_infeasible is None
        else _arm(result.best_infeasible, task),
        "stats": stats,
    }


def _miss_line(t: dict[str, Any]) -> str:
    by = f" by {t['by']:.1f} {t['by_unit']}" if t.get("by") else ""
    return f"    {t['name']}: {t['reason']}{by} ({t['detail']})"


def _count(n: int, what: str) -> str:
    return f"{n} {what}{'' if n == 1 else 's'}"


def _arm_lines(arm: dict[str, Any], payload: float) -> list[str]:
    reached = [t["name"] for t in arm["targets"] if t["reached"]]
    tq = arm["torque"]
    lines = [
        f"   cost: {arm['modules']} modules ({_count(arm['joints'], 'joint')} + "
        f"{_count(arm['modules'] - arm['joints'], 'link')}), "
        f"{arm['mass_kg']:.3f} kg"
        + (
            f", tour {arm['duration_s']:.2f} s (legs "
            + ", ".join(f"{x:.2f}" for x in arm["legs_s"])
            + " s)"
            if "duration_s" in arm
            else ""
        ),
        f"   reaches {len(reached)} of {len(arm['targets'])} targets collision-free: "
        f"{', '.join(reached) or '-'}",
        f"   worst torque margin at {payload:g} kg: {100 * tq['worst_margin_nominal']:.0f} % "
        f"({tq['joint']}, {tq['worst_torque_nm']:.2f} of {tq['nominal_nm']:g} N m nominal)",
    ]
    if not arm["home_ok"]:
        lines.append(f"   home pose in collision: {arm['home_detail']}")
    lines += [_miss_line(t) for t in arm["targets"] if not t["reached"]]
    lines += [f"   warning: {w}" for w in arm["grid_warnings"]]
    return lines


def report_text(doc: dict[str, Any]) -> str:
    s = doc["stats"]
    lines = [
        f"moirs design: scene {doc['scene']}, targets {', '.join(doc['targets'])}, inventory "
        f"{doc['inventory']}, payload {doc['payload_kg']:g} kg, seed {doc['seed']}",
        f"searched {len(s['classes'])} classes: {s['evaluated']} arms evaluated "
        f"({s['evaluated_per_s_per_worker']:.0f}/s per worker, {s['workers']} workers), "
        f"{s['toured']} tours planned, in {s['total_s']:.1f} s",
    ]
    if doc["feasible"]:
        lines[-1] += (
            f"; first feasible after {s['first_feasible_s']:.1f} s, best after {s['best_s']:.1f} s"
        )
        for arm in doc["ranked"]:
            lines += ["", f"#{arm['rank']} {arm['sequence']}", *_arm_lines(arm, doc["payload_kg"])]
    else:
        lines += ["", "no arm from this inventory reaches every target."]
        if doc["best_infeasible"] is not None:
            arm = doc["best_infeasible"]
            lines += [f"best arm found: {arm['sequence']}", *_arm_lines(arm, doc["payload_kg"])]
    return "\n".join(lines) + "\n"
