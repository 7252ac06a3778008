"""``moirs info SEQUENCE [--json] [--payload KG]``: kinematics and dynamics summary.

Prints the dof, total mass, reach, the DH table, the static torque margins beside the
epsilon rule, the self-clearance at q = 0 with the rest pose where q = 0 is not clear, and
any warnings. An arm with no collision-free pose is refused (exit 2, naming the parts).
``--json`` prints the model info instead, the payload of ``moirs/{robot}/model/info``
(schema ``common/fabric/schemas/model_info_full.json``).
"""

from __future__ import annotations

import argparse
import math
from typing import Any

from common.fabric.cli_types import number
from moirs.commands._common import add_model_arguments, load_sequence, warning_lines, write_report

__all__ = ["add_arguments", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_model_arguments(parser)
    parser.add_argument("--json", action="store_true", help="print the model info as JSON")
    parser.add_argument(
        "--payload",
        type=number("payload", "kg", minimum=0),
        default=0.0,
        metavar="KG",
        help="point mass at the tool, kg",
    )
    parser.add_argument(
        "--samples",
        type=number("samples", minimum=1, integer=True),
        default=2000,
        help="collision samples for the SRDF (default 2000)",
    )


def _text(info: dict[str, Any]) -> str:
    lines = [
        f"sequence  {info['sequence']}   ({info['model_id']})",
        f"dof       {info['dof']}",
        f"mass      {info['total_mass_kg']:.3f} kg (units: "
        + ", ".join(f"{m:.3f}" for m in info["masses"])
        + ")",
        f"reach     {info['reach_m']:.3f} m (joint 1 origin to tool, sampled)",
        "",
        "standard DH at q = 0 (m, rad):",
        f"  {'row':>3} {'a':>9} {'alpha':>9} {'d':>9} {'theta':>9}",
    ]
    lines += [
        f"  {i:>3} {r['a']:>9.4f} {r['alpha']:>9.4f} {r['d']:>9.4f} {r['theta']:>9.4f}"
        for i, r in enumerate(info["dh"], start=1)
    ]
    lines += [
        "",
        f"static torque margins, payload {info['payload_kg']:g} kg "
        f"(worst holding torque over {info['torque_check']['poses']} poses):",
        f"  {'joint':<8} {'kind':<4} {'worst Nm':>9} {'nominal':>8} {'margin':>7} "
        f"{'peak':>6} {'margin':>7}  epsilon rule",
    ]
    for m in info["static_torque_margins"]:
        eps = f"{'ok' if m['epsilon_ok'] else 'BROKEN'} ({m['same_kind_from_here']}/{m['epsilon']})"
        lines.append(
            f"  {m['joint']:<8} {m['kind']:<4} {m['worst_torque_nm']:>9.3f} {m['nominal_nm']:>8g} "
            f"{m['margin_nominal']:>7.0%} {m['peak_nm']:>6g} {m['margin_peak']:>7.0%}  {eps}"
        )
    if info["max_payload_unbounded"]:
        lines.append("largest payload under nominal: unbounded (gravity loads no joint)")
    elif info["max_payload_kg"] is None:
        lines.append("largest payload under nominal: none (over nominal without payload)")
    else:
        lines.append(f"largest payload under nominal: {info['max_payload_kg']:.3f} kg")
    col = info["collision"]
    lines.append(
        f"SRDF: {sum(col['disabled'].values())} pairs disabled ({col['disabled']}), "
        f"{col['enabled']} checked; {col['samples']} samples, seed {col['seed']}"
    )
    lines += _clearance_lines(info.get("clearance"))
    lines += warning_lines(info["warnings"])
    return "\n".join(lines) + "\n"


def _deg(q: list[float]) -> str:
    return "[" + ", ".join(f"{math.degrees(v):.1f}" for v in q) + "] deg"


def _clearance_lines(clearance: dict[str, Any] | None) -> list[str]:
    if clearance is None:
        return []
    d = clearance["distance_m"]
    shown = "no pair checked" if d is None else f"{d * 1e3:.1f} mm"
    lines = [
        f"self-clearance at q = 0: {shown} ({clearance['state']}; padding "
        f"{clearance['padding_m'] * 1e3:g} mm)"
    ]
    lines += [f"  {p['message']}" for p in clearance["pairs"]]
    rest = clearance["rest_pose_rad"]
    if rest is not None:
        lines.append(
            f"rest pose: {_deg(rest)}, self-clearance {clearance['rest_distance_m'] * 1e3:.1f} mm"
        )
    lines.append(f"power-up pose: {_deg(clearance['power_up_rad'])}")
    return lines


def run(args: argparse.Namespace) -> int:
    from common.model.model import build_complete_model

    sequence, catalogue = load_sequence(args.sequence, args.catalogue, rules=not args.no_rules)
    model = build_complete_model(
        sequence, catalogue=catalogue, payload_kg=args.payload, samples=args.samples
    )
    write_report(dict(model.info), args.json, _text)
    return 0
