"""Chaos against a whole ``moirs up`` for ``--minutes M`` (issue 21 item 6): see tests/chaos_rig.py.

Prints every event and every invariant violation with its time and the seed, and the number
of checks of each invariant. ``moirs up`` runs on ``--port`` (default 22100) of 127.0.0.1.
Exit status 1 when any invariant was violated.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import moirs.harness
from tests.chaos_rig import run_chaos


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=2.0)
    parser.add_argument("--seed", type=int, default=6)
    parser.add_argument("--spinners", type=int, default=2)
    parser.add_argument("--port", type=int, default=22100)
    parser.add_argument("--log-dir", type=Path, default=None)
    args = parser.parse_args()
    moirs.harness.free_tcp_port = lambda host="127.0.0.1": args.port  # type: ignore[assignment]
    with tempfile.TemporaryDirectory() as scratch:
        log_dir = args.log_dir or Path(scratch)
        report = run_chaos(args.seed, args.minutes * 60, log_dir, args.spinners)
    print(f"chaos seed {args.seed}, {args.minutes} min, {args.spinners} spinners")
    for t, event in report.events:
        print(f"  {t:8.2f} s  {event}")
    print(f"checks: {report.checks}")
    print(f"violations: {len(report.violations)}")
    for t, kind, what in report.violations:
        print(f"  {t:8.2f} s  {kind}: {what}")
    return 1 if report.violations else 0


if __name__ == "__main__":
    raise SystemExit(main())
