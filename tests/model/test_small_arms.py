"""The smallest arms get a model (issue 11 item 6).

An unplug can leave one or two modules on the chain; each must get a complete model, not a
ValueError. A seeded sweep over 1- and 2-unit chains, on-grid twists, including lone vertical
joints where gravity loads nothing (the torque check's pose grid is then a single pose).
"""

from __future__ import annotations

import random

import numpy as np
import pytest

from common.model.model import build_complete_model
from common.model.sequence import parse_sequence

PIVOTS = [-45, -30, -15, 0, 15, 30, 45, 60, 75, 90]
PORTS = [0, 30, 60, 90, 180, 270]


def _unit(rng: random.Random, kind: str) -> str:
    k = rng.randint(1, 4)
    params = []
    if rng.random() < 0.5:
        params.append(f"pivot={rng.choice(PIVOTS)}")
    if k >= 3 and rng.random() < 0.5:
        params.append(f"port={rng.choice(PORTS)}")
    return f"{kind}{k}" + (f"({','.join(params)})" if params else "")


def _small_chains(n: int, seed: int = 11) -> list[str]:
    rng = random.Random(seed)
    chains = [f"H{k}" for k in range(1, 5)] + ["H1-L1", "H1-H1", "H3-L4"]
    while len(chains) < n:
        first = _unit(rng, "H")
        chains.append(first if rng.random() < 0.4 else f"{first}-{_unit(rng, rng.choice('HL'))}")
    return chains


@pytest.mark.parametrize("text", _small_chains(24))
def test_a_one_or_two_module_chain_gets_a_complete_model(text: str) -> None:
    sequence = parse_sequence(text)
    model = build_complete_model(sequence, samples=200)
    info = model.info
    dof = len(sequence.units)
    assert info["dof"] == dof
    assert len(info["static_torque_margins"]) == dof
    for joint in info["static_torque_margins"]:
        assert np.isfinite(joint["worst_torque_nm"]) and joint["worst_torque_nm"] >= 0.0
    assert model.robot.model.nq == dof
