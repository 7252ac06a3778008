"""modelgen never keeps a stale model (issue 11 item 6), and publishes the clearance.

A real modelgen (``services.modelgen.service.Modelgen``) on a real Zenoh session; a client
session asks ``model/*`` as the planner and the bus do.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from typing import Any

from common.fabric import keys
from common.fabric.service import Service
from services.modelgen.service import Modelgen

ROBOT = "stale"


def _info(session: Any) -> tuple[dict[str, Any] | None, dict[str, Any] | None]:
    """(model info, None) or (None, error) from a query on model/info."""
    for reply in session.get(keys.model_info(ROBOT), timeout=2.0):
        if reply.ok is not None:
            return json.loads(reply.ok.payload.to_bytes()), None
        return None, json.loads(reply.err.payload.to_bytes())["error"]
    return None, None


def _until(
    session: Any, ok: Callable[[dict[str, Any] | None, dict[str, Any] | None], bool]
) -> tuple[Any, Any]:
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        info, error = _info(session)
        if ok(info, error):
            return info, error
        time.sleep(0.05)
    raise AssertionError(f"model/info never matched; last {info!r}, {error!r}")


def test_every_sequence_gets_a_model_or_a_withdrawal_that_says_why(zenoh_session) -> None:  # type: ignore[no-untyped-def]
    client = zenoh_session()
    with Service(zenoh_session(), ROBOT, "modelgen", handle_signals=False) as svc:
        gen = Modelgen(svc)
        gen.start()
        arm = "H4(port=30)-H1(pivot=-45)-H1(pivot=60)-L1(pivot=60)-L3(pivot=90,port=90)"
        gen.submit(arm)
        info, _ = _until(client, lambda i, e: i is not None and i["sequence"] == arm)
        assert info["clearance"]["state"] == "contact"
        assert info["clearance"]["power_up_rad"] == info["clearance"]["rest_pose_rad"]
        old_id = info["model_id"]

        # Unplugged down to one module: its own model, or no model and the reason; never
        # the 5-module arm that is gone.
        gen.submit("H4(port=30)")
        info, error = _until(client, lambda i, e: (i or {}).get("model_id") != old_id)
        if info is not None:
            assert info["sequence"] == "H4(port=30)" and info["dof"] == 1
        else:
            assert error["kind"] == "no_model" and "'H4(port=30)'" in error["message"]

        # A two-module chain gets a model.
        gen.submit("H1-L1")
        info, _ = _until(client, lambda i, e: i is not None and i["sequence"] == "H1-L1")
        assert info["dof"] == 2 and info["clearance"]["state"] == "clear"

        # A sequence that has no model at all withdraws the last one, and says why.
        gen.submit("H1-L1(port=30)")
        _, error = _until(client, lambda i, e: i is None and e is not None)
        assert error["kind"] == "no_model"
        assert "no model for 'H1-L1(port=30)'" in error["message"] and "port" in error["message"]
        assert gen.current is None and gen.refusal == error["message"]

        gen.submit("")
        _, error = _until(client, lambda i, e: e is not None and "empty" in e["message"])
        assert error["kind"] == "no_model"
