"""Reconfigure the simulated chain of a running ``moirs up`` to a designed arm.

The chain keeps the units it shares with the winner from the base; the first differing
module is unplugged (``sim/unplug``: the modules behind it go with it), and once discovery
reports the shortened chain the winner's remaining units are plugged at the end, base first
(``sim/plug``). Discovery, modelgen and
the planner follow by themselves; :func:`plug_sequence` returns once ``model/info`` shows
the winner.
"""

from __future__ import annotations

import json
import time
from typing import Any

import zenoh

from common.fabric import keys
from common.fabric.exceptions import MoirsError
from common.model.sequence import Sequence, format_sequence, format_unit, parse_sequence
from moirs.harness import wait_info

__all__ = ["current_sequence", "plug_sequence"]


def current_sequence(session: zenoh.Session, robot: str, timeout_s: float) -> Sequence | None:
    """The chain discovery reports now; None for an empty chain (discovery's error reply)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        for reply in session.get(keys.discovery_sequence(robot), timeout=1.0):
            if reply.ok is not None:
                text = json.loads(bytes(reply.ok.payload.to_bytes())).get("sequence") or ""
                return parse_sequence(text) if text else None
            return None  # discovery answered with an error: it has found no module
        time.sleep(0.1)
    raise MoirsError(
        f"no reply on {keys.discovery_sequence(robot)} within {timeout_s} s: is `moirs up` running?"
    )


def plug_sequence(
    session: zenoh.Session,
    winner: Sequence,
    robot: str = keys.DEFAULT_ROBOT,
    timeout_s: float = 60.0,
) -> dict[str, Any]:
    """Unplug and plug until the chain is ``winner``; returns the new ``model/info``."""
    now = current_sequence(session, robot, timeout_s)
    have = now.units if now is not None else ()
    keep = 0
    while keep < min(len(have), len(winner.units)) and have[keep] == winner.units[keep]:
        keep += 1
    if keep < len(have):
        session.put(keys.sim_unplug(robot), json.dumps({"position": keep + 1}))
        # Plug and unplug are separate keys, so their order is not guaranteed: plug only once
        # discovery has seen the cut.
        prefix = winner.units[:keep]
        deadline = time.monotonic() + timeout_s
        while True:
            now = current_sequence(session, robot, timeout_s)
            if (now.units if now is not None else ()) == prefix:
                break
            if time.monotonic() > deadline:
                raise MoirsError(
                    f"unplugging at position {keep + 1} did not show within {timeout_s} s"
                )
            time.sleep(0.1)
    for unit in winner.units[keep:]:
        session.put(keys.sim_plug(robot), json.dumps({"unit": format_unit(unit)}))
    target = format_sequence(winner)
    try:
        return wait_info(session, lambda i: i.get("sequence") == target, timeout_s, robot)
    except TimeoutError as exc:
        raise MoirsError(f"the chain did not become {target}: {exc}") from None
