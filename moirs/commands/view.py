"""``moirs view [--port P]``: the live arm in the browser; ``--sequence SEQ``: a static model.

Live, the viewer is a Zenoh client like every service (the shared Zenoh flags apply); with
``--sequence`` it builds the URDF itself and needs nothing else running. Either way the page
is served on 127.0.0.1 only.
"""

from __future__ import annotations

import argparse
import threading

from common.fabric.service import service_cli
from moirs.commands._common import add_catalogue_argument, load_sequence

__all__ = ["add_arguments", "run"]


def _add_view_arguments(parser: argparse.ArgumentParser) -> None:
    from viewer import live

    live.add_arguments(parser)
    parser.add_argument(
        "--sequence",
        metavar="SEQ",
        help="show this sequence with joint sliders, with no services running",
    )
    add_catalogue_argument(parser, help="extra catalogue data file (repeatable; with --sequence)")


def _live_main(conf: object, args: argparse.Namespace) -> int:
    from viewer import live

    return live.main(conf, args)  # type: ignore[arg-type]


add_arguments, _run_live = service_cli(_live_main, _add_view_arguments)


def _run_static(args: argparse.Namespace) -> int:
    from viewer.scene import start_server
    from viewer.static import StaticView

    sequence, catalogue = load_sequence(args.sequence, args.catalogue)
    server = start_server(args.port)
    view = StaticView(server, sequence, catalogue)
    print(
        f"moirs view: {args.sequence} on http://127.0.0.1:{server.get_port()}/ (Ctrl-C stops)",
        flush=True,
    )
    try:
        threading.Event().wait()  # until Ctrl-C: moirs.cli says "interrupted", exits 130
    finally:
        view.close()
        server.stop()
    return 0


def run(args: argparse.Namespace) -> int:
    # The viewer's imports and first scene take seconds on a busy machine: say so at once,
    # on stdout beside the address line (stderr keeps to one line for an error).
    what = f"static view of {args.sequence}" if args.sequence is not None else "live view"
    print(f"moirs view: starting the {what} (Ctrl-C stops)", flush=True)
    if args.sequence is not None:
        return _run_static(args)
    return _run_live(args)
