"""``moirs dh2seq FILE [--json] [--continuous]``: a DH table -> a sequence, and its fidelity.

FILE is CSV with the header ``a,alpha,d,theta`` (standard DH, metres and radians), or the
same rows as YAML or JSON. Prints the sequence, the twists and, row by row, the target
and realized joint-axis geometry with the residuals (docs/dh-conversion.md), and the joint
map ``q_moirs = sign * q_dh + offset``: ``sign = -1`` where a joint's axis is reversed
against the table (``alpha`` read as ``alpha +- 180 deg``, which a pivot can realize).
``--json`` output follows ``common/fabric/schemas/dh2seq.json``.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path
from typing import Any

from moirs.commands._common import (
    add_catalogue_argument,
    catalogue_of,
    warning_lines,
    write_report,
)

__all__ = ["add_arguments", "run", "to_json"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("file", type=Path, help="DH table: .csv (a,alpha,d,theta), .yaml or .json")
    parser.add_argument("--json", action="store_true", help="print the result as JSON")
    parser.add_argument(
        "--continuous",
        action="store_true",
        help="exact twists (a custom printed twist unit) instead of the hardware grid",
    )
    add_catalogue_argument(parser)


def to_json(conversion: Any) -> dict[str, Any]:
    max_a, max_alpha, max_d = conversion.max_errors()
    return {
        "sequence": conversion.text,
        "mode": "continuous" if conversion.continuous else "discrete",
        "twists": [
            {
                "position": i,
                "unit": f"{u.kind}{u.k}",
                "pivot_deg": u.pivot_deg,
                "port_deg": u.port_deg,
            }
            for i, u in enumerate(conversion.sequence.units, start=1)
        ],
        "rows": [
            {
                "row": r.row,
                "rule": r.rule,
                "tool": r.tool,
                "target": {"a": r.target[0], "alpha": r.target[1], "d": r.target[2]},
                "realized": {"a": r.realized[0], "alpha": r.realized[1], "d": r.realized[2]},
                "error": {"a": r.error_a_m, "alpha": r.error_alpha_rad, "d": r.error_d_m},
                "flipped_axes": list(r.flipped_axes),
            }
            for r in conversion.rows
        ],
        "flipped_joints": list(conversion.flipped_joints),
        "joint_map": [
            {
                "joint": j.joint,
                "sign": j.sign,
                "offset_rad": j.offset_rad,
                "dh_limits_rad": [j.dh_lower_rad, j.dh_upper_rad],
            }
            for j in conversion.joints
        ],
        "max_error": {"a": max_a, "alpha": max_alpha, "d": max_d},
        "candidates": conversion.candidates,
        "warnings": list(conversion.warnings),
    }


def _text(doc: dict[str, Any]) -> str:
    lines = [f"sequence  {doc['sequence']}   ({doc['mode']} twists)", "", "twists:"]
    lines += [
        f"  {t['position']}: {t['unit']:<3} pivot {t['pivot_deg']:g} deg, "
        f"port {t['port_deg']:g} deg"
        for t in doc["twists"]
    ]
    lines += [
        "",
        "fidelity (joint-axis geometry; a, d in m, alpha in rad; target -> realized, |error|):",
    ]
    for r in doc["rows"]:
        t, z, e = r["target"], r["realized"], r["error"]
        label = "tool" if r["tool"] else f"{r['row']}->{r['row'] + 1}"
        lines.append(
            f"  row {r['row']} ({label}): a {t['a']:.4f}->{z['a']:.4f} ({e['a']:.4f})  "
            f"alpha {t['alpha']:.4f}->{z['alpha']:.4f} ({e['alpha']:.4f})  "
            f"d {t['d']:.4f}->{z['d']:.4f} ({e['d']:.4f})   [{r['rule']}]"
            + "".join(f" [joint {j} reversed]" for j in r["flipped_axes"])
        )
    m = doc["max_error"]
    lines.append(
        f"max joint residual: a {m['a']:.4f} m, alpha {m['alpha']:.4f} rad "
        f"({math.degrees(m['alpha']):.1f} deg), d {m['d']:.4f} m"
    )
    lines += [
        "",
        "joint map (q_moirs = sign * q_dh + offset; the URDF and limits are the sequence's):",
    ]
    for j in doc["joint_map"]:
        lo, hi = j["dh_limits_rad"]
        reversed_ = "  axis reversed: q_dh = -(q_moirs - offset)" if j["sign"] < 0 else ""
        lines.append(
            f"  joint {j['joint']}: q_moirs = {'+' if j['sign'] > 0 else '-'}q_dh "
            f"{j['offset_rad']:+.4f} rad, limits in q_dh [{lo:.4f}, {hi:.4f}]{reversed_}"
        )
    lines += warning_lines(doc["warnings"])
    return "\n".join(lines) + "\n"


def run(args: argparse.Namespace) -> int:
    from common.model.dh import load_dh
    from common.model.dh_sequence import dh_to_sequence

    conversion = dh_to_sequence(
        load_dh(args.file), continuous=args.continuous, catalogue=catalogue_of(args.catalogue)
    )
    write_report(to_json(conversion), args.json, _text)
    return 0
