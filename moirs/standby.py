"""A warm spare of a supervised service: imported, parsed, and waiting for its turn.

A restarted Python service spends most of its first seconds starting the interpreter and
importing numpy, pinocchio, OMPL and Zenoh; on a busy computer that alone passes the 3 s in
which a cell must be ready again after a crash (issue 21). So ``moirs up`` keeps one spare
of each child (:mod:`moirs.commands.supervisor`): the same command line, started with
:data:`STANDBY_ENV` set. :func:`moirs.cli.main` parses the arguments, which imports the
command's module, then calls :func:`wait_for_turn`; it returns when the supervisor writes a
line to the spare's stdin, and the spare goes on as the service, opening its Zenoh session
only then. An EOF instead (the supervisor stopped or died) ends it quietly.

A spare holds no session, no socket and no thread of its own while it waits: it costs its
memory, not CPU.
"""

from __future__ import annotations

import os
import sys

__all__ = ["GO", "STANDBY_ENV", "is_spare", "wait_for_turn"]

#: set (to "1") in a spare's environment; removed once it takes over, so that the service's
#: own child processes (the bus's gateway) never wait for a turn
STANDBY_ENV = "MOIRS_STANDBY"
#: what the supervisor writes to a spare's stdin to make it the service
GO = b"go\n"


def is_spare() -> bool:
    return os.environ.get(STANDBY_ENV) == "1"


def wait_for_turn() -> bool:
    """Block until the supervisor's :data:`GO` (True) or an EOF on stdin (False).

    On True, stdin is /dev/null again, as for a service started cold; a supervisor (or a
    test) tells a waiting spare from a service by its stdin being a pipe.
    """
    line = sys.stdin.buffer.readline()
    os.environ.pop(STANDBY_ENV, None)
    if line != GO:
        return False
    devnull = os.open(os.devnull, os.O_RDONLY)
    os.dup2(devnull, 0)
    os.close(devnull)
    return True
