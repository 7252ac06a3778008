"""``moirs status [--robot R] [--json] [--wait S]``: every service's state on the current model.

Reads the services' own status keys (``moirs/{robot}/status/*``), their liveliness tokens,
discovery's sequence and modelgen's ``model/info`` (:class:`common.fabric.readiness.StatusBoard`)
and prints one line per service: its state, the model it is on, since when and why. The
system is *ready* when every running service is ``ready`` on the model of the chain
(docs/architecture.md). ``--wait S`` waits up to S seconds for that; a system that is not
ready then exits 7 (``ExitCode.NOT_READY``; 1 stays "no router").
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from typing import Any

__all__ = ["add_arguments", "run", "status_document", "status_text"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from common.fabric.cli_types import number
    from common.fabric.zenoh_conf import add_zenoh_arguments

    parser.add_argument("--json", action="store_true", help="print the table as JSON")
    parser.add_argument(
        "--wait",
        type=number("wait", "s", minimum=0),
        default=0.0,
        metavar="S",
        help="wait up to S seconds for every running service to be ready on the current "
        "model; exit 7 if it is not (default: 0, print what is now)",
    )
    add_zenoh_arguments(parser)


def status_document(board: Any) -> dict[str, Any]:
    """What ``--json`` prints: the chain, the current model, readiness and every service."""
    statuses = board.statuses()
    alive = board.alive()
    current = board.current_model_id()
    chain = board.chain
    names = sorted(set(statuses) | alive)
    services = []
    for name in names:
        status = statuses.get(name)
        row: dict[str, Any] = {"service": name, "alive": name in alive}
        if status is not None:
            row.update(status.to_dict())
        else:
            row.update(state=None, model_id=None, reason="no status published")
        services.append(row)
    ready = current is not None and board.ready_on(sorted(alive)) == current
    return {
        "robot": board.robot,
        "sequence": chain.sequence if chain is not None else None,
        "model_id": current,
        "ready": ready,
        "services": services,
    }


def _since(since_ns: int | None, now_ns: int) -> str:
    if not since_ns:
        return "-"
    seconds = max(0.0, (now_ns - since_ns) / 1e9)
    if seconds < 120:
        return f"{seconds:.1f} s"
    if seconds < 7200:
        return f"{seconds / 60:.0f} min"
    return f"{seconds / 3600:.1f} h"


def status_text(doc: dict[str, Any], now_ns: int | None = None) -> str:
    """The table a person reads."""
    now_ns = time.time_ns() if now_ns is None else now_ns
    chain = doc["sequence"] or "empty (or not discovered)"
    verdict = "ready" if doc["ready"] else "not ready"
    lines = [f"robot {doc['robot']}: chain {chain}, model {doc['model_id'] or '-'}: {verdict}"]
    rows = [("service", "state", "model", "since", "reason")]
    for row in doc["services"]:
        state = row["state"] or "?"
        if not row["alive"]:
            state = f"gone ({state})"
        on_other = row["model_id"] not in (None, doc["model_id"])
        model = (row["model_id"] or "-") + (" (not current)" if on_other else "")
        rows.append(
            (row["service"], state, model, _since(row.get("since_ns"), now_ns), row["reason"])
        )
    widths = [max(len(r[i]) for r in rows) for i in range(4)]
    for r in rows:
        cells = [r[i].ljust(widths[i]) for i in range(4)]
        lines.append("  ".join([*cells, r[4]]).rstrip())
    if len(rows) == 1:
        lines.append("no service is running for this robot (`moirs up` starts them)")
    return "\n".join(lines) + "\n"


def _wait(board: Any, wait_s: float) -> str:
    """Wait for every running service to be ready, the set read anew as services start (a
    ``moirs up`` still starting its children has its own status, ``up``, not ready yet);
    "" when ready, else why not."""
    from moirs.commands.up_story import SILENT_S  # a service that never reports counts out

    deadline = time.monotonic() + wait_s
    why = "no service is running"
    while True:
        names = sorted(board.alive())
        slice_s = max(0.0, min(deadline - time.monotonic(), 1.0))
        try:
            board.wait_ready(names, slice_s, silent_s=SILENT_S)
            if names and sorted(board.alive()) == names:
                return ""
            time.sleep(0.1)  # no service yet, or one came meanwhile: look again
        except TimeoutError as exc:
            why = str(exc).split(": ", 1)[-1]
        if time.monotonic() >= deadline:
            return f"not ready within {wait_s:g} s: {why}"


def run(args: argparse.Namespace) -> int:
    from common.fabric.readiness import StatusBoard
    from common.fabric.session import open_client
    from common.fabric.zenoh_conf import zenoh_config_from_args

    with (
        open_client(zenoh_config_from_args(args)) as session,
        StatusBoard(session, args.robot) as board,
    ):
        not_ready = ""
        if args.wait > 0:
            not_ready = _wait(board, args.wait)
        doc = status_document(board)
    if args.json:
        json.dump(doc, sys.stdout, indent=2)
        sys.stdout.write("\n")
    else:
        sys.stdout.write(status_text(doc))
    if not_ready:
        print(f"moirs status: {not_ready}", file=sys.stderr)
        from moirs.exits import ExitCode

        return ExitCode.NOT_READY  # not 1, which is "no router": a script can tell them apart
    return 0
