"""A seeded 2-minute chaos run against ``moirs up`` (issue 21 item 6; ``bench/bench_chaos.py
--minutes M`` runs longer ones). Every invariant violation found fails the test, with the seed
and the events that led to it.

It was an expected failure until 2026-12-25, when 30 minutes of seed 7 found none of its
invariants broken (docs/benchmarks.md). It is deselected from ``make test`` for its length and
its two spinning processes (``pytest -m chaos`` runs it), not for what it finds."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.chaos_rig import run_chaos

pytestmark = [pytest.mark.slow, pytest.mark.chaos]

SEED = 6
SECONDS = 120.0


def test_chaos_for_two_minutes_violates_no_invariant(tmp_path: Path) -> None:
    report = run_chaos(SEED, SECONDS, tmp_path)
    assert report.checks.get("sequence", 0) > 100 and report.checks.get("ready", 0) > 0
    assert report.violations == [], (
        f"seed {SEED}: {report.violations}\nevents: {report.events}\nchecks: {report.checks}"
    )
