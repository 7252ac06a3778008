"""Compile pyzeros's Cython codecs (cydr) once, before the tests that use them.

A new venv compiles cydr's helper module and pyzeros's attachment codec: 25-40 s of C
compiler on this machine, inside the first pyzeros test. ``make test`` runs this beside the
linters instead, on the core they leave idle. The cache is the one tests/ros2/test_ros2_action.py
names (``$CYDR_CACHE_DIR``, default ``~/.cache/cydr``).
"""

from __future__ import annotations

import os
import time
from pathlib import Path

CACHE_DIR = str(Path.home() / ".cache" / "cydr")


def main() -> None:
    os.environ.setdefault("CYDR_CACHE_DIR", CACHE_DIR)
    t0 = time.monotonic()
    from pyzeros.builtin_msgs import Attachment

    Attachment().serialize()
    print(f"pyzeros codecs ready in {time.monotonic() - t0:.1f} s ({os.environ['CYDR_CACHE_DIR']})")


if __name__ == "__main__":
    main()
