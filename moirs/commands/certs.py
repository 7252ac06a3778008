"""``moirs certs DIR``: a CA, one certificate per role, their Zenoh configs (docs/security.md)."""

from __future__ import annotations

import argparse
from pathlib import Path

__all__ = ["add_arguments", "run"]


def _days(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"certificate lifetime {text!r}: expected whole days >= 1")
    return value


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("dir", type=Path, metavar="DIR", help="directory to write (created)")
    parser.add_argument(
        "--host",
        action="append",
        default=[],
        metavar="NAME",
        help="another DNS name or IP address of the router, repeatable (always valid for: "
        "localhost, 127.0.0.1, zenohd)",
    )
    parser.add_argument(
        "--connect",
        default="tls/127.0.0.1:7447",
        metavar="ENDPOINT",
        help="router endpoint written into the ROLE.json5 client configs "
        "(default tls/127.0.0.1:7447; docker-compose uses tls/zenohd:7447)",
    )
    parser.add_argument(
        "--listen",
        default="tls/127.0.0.1:7447",
        metavar="ENDPOINT",
        help="endpoint written into router.json5 (default tls/127.0.0.1:7447)",
    )
    parser.add_argument(
        "--days", type=_days, default=365, metavar="N", help="lifetime of every certificate"
    )
    group = parser.add_mutually_exclusive_group()
    group.add_argument(
        "--force", action="store_true", help="replace an existing CA and every certificate"
    )
    group.add_argument(
        "--exist-ok",
        action="store_true",
        help="if DIR already holds a complete set, keep it and succeed (for containers)",
    )


def run(args: argparse.Namespace) -> int:
    from common.fabric.certs import ROLES, CertDir, make_certs

    existing = CertDir(args.dir)
    if args.exist_ok and existing.ca.exists():
        existing.check()
        print(f"moirs certs: keeping the certificates in {args.dir}")
        return 0
    certs = make_certs(
        args.dir,
        hosts=args.host,
        connect=args.connect,
        listen=args.listen,
        days=args.days,
        force=args.force,
    )
    print(f"wrote a CA and certificates for {', '.join(ROLES)} and the router to {certs.path}")
    print(f"  client configs: {certs.path}/ROLE.json5; router config: {certs.router_config}")
    print(f"  run the system with: moirs up --secure {certs.path}")
    return 0
