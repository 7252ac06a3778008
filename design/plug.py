"""Reconfigure the simulated chain of a running ``moirs up`` to a given arm.

The chain keeps the units it shares with the target from the base; the first differing
module is unplugged (``sim/unplug``: the modules behind it go with it), and the target's
remaining units are plugged at the end, base first (``sim/plug``). Each command goes as a
query when the simulator serves that form (its :class:`~common.fabric.messages.Ack` says
accepted or refused, and a refusal stops here), else as a put. The unplug is only followed
by plugs once discovery has seen the cut: as a put, plug and unplug are separate keys whose
order Zenoh does not keep, and either way a module plugged while discovery rescans the
shortened chain may be found late. Discovery, modelgen and the planner follow by themselves;
:func:`plug_sequence` returns once ``model/info`` shows the target.
"""

from __future__ import annotations

import contextlib
import json
import time
from collections.abc import Callable
from typing import Any

import zenoh

from common.fabric import keys
from common.fabric.exceptions import MoirsError
from common.fabric.messages import Message, Plug, Unplug
from common.model.sequence import Sequence, format_sequence, format_unit, parse_sequence
from moirs.harness import wait_info

__all__ = ["PlugRefused", "current_sequence", "plug_sequence", "sequence_from_document"]

Say = Callable[[str], None]


class PlugRefused(MoirsError):
    """The simulator refused a plug or an unplug (kind ``plug_refused``)."""

    kind = "plug_refused"
    exit_status = 3

    def __init__(self, message: str, details: dict[str, Any]) -> None:
        super().__init__(message)
        self.details = details


def sequence_from_document(doc: Any, where: str) -> str:
    """The arm a JSON document names: ``moirs design --json``'s best arm, or ``{"sequence"}``."""
    if isinstance(doc, dict):
        ranked = doc.get("ranked")
        if isinstance(ranked, list):
            if ranked and isinstance(ranked[0], dict) and ranked[0].get("sequence"):
                return str(ranked[0]["sequence"])
            best = (doc.get("best_infeasible") or {}).get("sequence")
            raise MoirsError(
                f"{where}: the design found no feasible arm"
                + (f" (the closest was {best})" if best else "")
                + ": nothing to plug"
            )
        if isinstance(doc.get("sequence"), str) and doc["sequence"]:
            return str(doc["sequence"])
    raise MoirsError(
        f"{where}: expected the JSON of `moirs design --json` (a 'ranked' list) or an object "
        f"with a 'sequence', got {json.dumps(doc)[:80]}"
    )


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
        f"no reply on {keys.discovery_sequence(robot)} within {timeout_s:g} s: "
        "is `moirs up` running?"
    )


def _send(session: zenoh.Session, key: str, message: Message, timeout_s: float) -> str | None:
    """Send a simulator command; the chain the simulator then has (its ``Ack``), or None
    when it serves only the put form."""
    from common.fabric.service import NoAnswerError, command, put

    t0 = time.monotonic()
    try:
        ack = command(session, key, message, timeout_s=timeout_s)
    except NoAnswerError:
        if time.monotonic() - t0 >= 0.5 * timeout_s:
            # someone took the query and did not answer: a put might apply it twice
            raise NoAnswerError(
                f"the simulator did not answer on {key} within {timeout_s:g} s"
            ) from None
        put(session, key, message)  # a simulator of the put form only
        return None
    if not ack.accepted:
        raise PlugRefused(
            f"the simulator refused {message.to_dict()} on {key}: {ack.reason}",
            {"key": key, "command": message.to_dict(), **dict(ack.details)},
        )
    return str(ack.details.get("sequence", ""))


def _wait_chain(
    session: zenoh.Session, robot: str, units: tuple[Any, ...], timeout_s: float, what: str
) -> None:
    deadline = time.monotonic() + timeout_s
    while True:
        now = current_sequence(session, robot, timeout_s)
        if (now.units if now is not None else ()) == units:
            return
        if time.monotonic() > deadline:
            raise MoirsError(f"{what} did not show within {timeout_s:g} s")
        time.sleep(0.1)


def _text(units: tuple[Any, ...]) -> str:
    return format_sequence(Sequence(units)) if units else ""


def _reconfigure(
    session: zenoh.Session,
    robot: str,
    have: tuple[Any, ...],
    target: Sequence,
    timeout_s: float,
    tell: Say,
) -> tuple[int | None, list[str], bool]:
    """Unplug from the first unit ``have`` does not share with ``target``, plug the rest;
    ``(unplugged_at, plugged, as_said)``: ``as_said`` is False when an acknowledgement
    showed a chain other than the one ``have`` claimed (discovery was behind)."""
    reply_s = min(timeout_s, 5.0)
    keep = 0
    while keep < min(len(have), len(target.units)) and have[keep] == target.units[keep]:
        keep += 1
    unplugged_at = None
    if keep < len(have):
        unplugged_at = keep + 1
        chain = _send(session, keys.sim_unplug(robot), Unplug(position=keep + 1), reply_s)
        tell(f"unplugged the modules from position {keep + 1} on ({len(have) - keep})")
        if chain is not None and chain != _text(target.units[:keep]):
            return unplugged_at, [], False
        # Plug only once discovery has seen the cut, acknowledged or not: a module plugged
        # while discovery still rescans the shortened chain is found late, or not at all.
        _wait_chain(
            session, robot, target.units[:keep], timeout_s, f"unplugging at position {keep + 1}"
        )
    plugged = []
    for position, unit in enumerate(target.units[keep:], start=keep + 1):
        text = format_unit(unit)
        chain = _send(session, keys.sim_plug(robot), Plug(unit=text), reply_s)
        plugged.append(text)
        tell(f"plugged {text} at position {position}")
        if chain is not None and chain != _text(target.units[:position]):
            return unplugged_at, plugged, False
    return unplugged_at, plugged, True


def plug_sequence(
    session: zenoh.Session,
    target: Sequence,
    robot: str = keys.DEFAULT_ROBOT,
    timeout_s: float = 60.0,
    say: Say | None = None,
) -> dict[str, Any]:
    """Unplug and plug until the chain is ``target``; returns the new ``model/info`` with
    ``unplugged_at`` (1-based, or None) and ``plugged`` (the units plugged) added."""
    tell = say or (lambda _text: None)
    now = current_sequence(session, robot, timeout_s)
    have = now.units if now is not None else ()
    unplugged_at, plugged, as_said = _reconfigure(session, robot, have, target, timeout_s, tell)
    if not as_said:
        # The simulator's own answer is the truth: start from a bare base this time.
        tell("the chain was not what discovery said: unplugging every module, plugging again")
        with contextlib.suppress(PlugRefused):  # refused: nothing plugged, nothing to unplug
            _send(session, keys.sim_unplug(robot), Unplug(position=1), min(timeout_s, 5.0))
        _wait_chain(session, robot, (), timeout_s, "unplugging every module")
        unplugged_at, plugged, as_said = _reconfigure(session, robot, (), target, timeout_s, tell)
        unplugged_at = 1
        if not as_said:
            raise MoirsError(f"the simulated chain does not become {format_sequence(target)}")
    wanted = format_sequence(target)
    tell(f"waiting for the model of {wanted}")
    try:
        info = wait_info(session, lambda i: i.get("sequence") == wanted, timeout_s, robot)
    except TimeoutError as exc:
        raise MoirsError(f"the chain did not become {wanted}: {exc}") from None
    return {**info, "unplugged_at": unplugged_at, "plugged": plugged}
