"""Property: power-ups of random valid arms under load never publish a chain that is not there.

Issue 21 item 3: with four spinning processes on the two cores, discovery (a process) and the
simulated arm (a process with the twin's dynamics) on the ``zenoh`` CAN interface. Every
published sequence must be a prefix of the powered arm, module for module and serial for
serial, and the full arm must follow within 2 s of the first sequence.
``bench/bench_discovery.py`` runs 200 of them and prints the figures.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.discovery_rig import PowerUpRig, Spinners, random_arms, summarize

pytestmark = pytest.mark.slow

SEED = 2112
POWER_UPS = 12
SPINNERS = 4


def test_power_ups_under_load_publish_no_wrong_chain(tmp_path: Path) -> None:
    log = tmp_path / "discovery.log"
    with Spinners(SPINNERS), PowerUpRig(log=log) as rig:
        results = [rig.power_up(arm) for arm in random_arms(SEED, POWER_UPS)]
    summary = summarize(results)
    context = f"{summary}\n--- discovery log ---\n{log.read_text()[-4000:]}"
    assert summary["wrong"] == [], context
    assert summary["never_full"] == [], context
    assert summary["full_over_2s_after_first"] == [], context
    assert len(results) == POWER_UPS
