"""A seeded 2-minute chaos run against ``moirs up`` (issue 21 item 6; ``bench/bench_chaos.py
--minutes M`` runs longer ones). Every invariant violation found fails the test, with the seed
and the events that led to it."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.chaos_rig import run_chaos

pytestmark = [pytest.mark.slow, pytest.mark.chaos]

#: what the 2-minute runs still find (docs/benchmarks.md, 2026-12-18): real violations, kept
#: visible as an expected failure until they are fixed, not hidden by a looser invariant.
#: The overspeed of a starved simulator is fixed (0 `limits` in the last runs of seeds 6, 7)
KNOWN = (
    "seeds 6, 7: discovery published an empty or short chain for more than 1 s after false "
    "heartbeat losses at load 4-8, and a killed service took up to 6 s to be ready again"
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
