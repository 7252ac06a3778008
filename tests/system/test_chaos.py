"""A seeded 2-minute chaos run against ``moirs up`` (issue 21 item 6; ``bench/bench_chaos.py
--minutes M`` runs longer ones). Every invariant violation found fails the test, with the seed
and the events that led to it."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.chaos_rig import run_chaos

pytestmark = [pytest.mark.slow, pytest.mark.chaos]

#: what the chaos runs still find (docs/benchmarks.md, 2026-12-24: seed 7 for 30 minutes; the
#: 2-minute run of seed 6 found none that day): real violations, kept visible as an expected
#: failure until they are fixed, not hidden by a looser invariant. Discovery's wrong or short
#: chains of 2026-12-18 are gone (0 `sequence` in 35,727 checks)
KNOWN = (
    "a service killed three times within seconds is not ready again 3 s after the last event "
    "(2 of 230 checks in 30 minutes of seed 7 on 2026-12-25: the planner killed at 609.9, "
    "616.9 and 618.6 s met the supervisor's back-off for a crash loop). Since warm spares, "
    "state keys with blocking congestion control and a board that forgets a dead session's "
    "status: 0 of 76 in 10 minutes and 0 of 20 in 3 minutes of seed 7; limits, sequence, "
    "trajectory and recording 0 in every run"
)

SEED = 6
SECONDS = 120.0


@pytest.mark.xfail(reason=KNOWN, strict=False)
def test_chaos_for_two_minutes_violates_no_invariant(tmp_path: Path) -> None:
    report = run_chaos(SEED, SECONDS, tmp_path)
    assert report.checks.get("sequence", 0) > 100 and report.checks.get("ready", 0) > 0
    assert report.violations == [], (
        f"seed {SEED}: {report.violations}\nevents: {report.events}\nchecks: {report.checks}"
    )
