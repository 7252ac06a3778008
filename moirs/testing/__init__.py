"""Test your own code against moirs: pytest fixtures, a replay with a clock you drive, waits.

Installed as a pytest plugin (the ``pytest11`` entry point ``moirs``), so a project that has
moirs installed gets the fixtures with no ``conftest.py`` (docs/testing.md):

- ``moirs_system``: ``moirs up`` on a free loopback port (:class:`moirs.harness.UpProcess`),
  with the sequence of ``@pytest.mark.moirs_system(sequence=...)``, ready when the test starts;
- ``moirs_session``: a Zenoh client session of that system;
- ``moirs_router`` / ``moirs_router_session``: a bare Zenoh router and a client of it, for a
  replay without a running system;
- ``moirs_replay``: ``moirs_replay(path, ...)`` -> a :class:`Replay` of an MCAP recording that
  sends nothing until the test moves its clock;

and the waits :func:`wait_until`, :func:`wait_sample` (readiness and acknowledgements, not
sleeps): ``moirs_system.wait_ready()`` (the services' ``status/*`` keys) and
``moirs_system.plug(...)`` (an :class:`~common.fabric.messages.Ack`) come from the harness.
"""

from moirs.testing.replay import Replay, ReplayedMessage
from moirs.testing.waiting import SampleLog, wait_sample, wait_until

__all__ = ["Replay", "ReplayedMessage", "SampleLog", "wait_sample", "wait_until"]
