"""The ``moirs`` pytest plugin (``pytest11`` entry point): fixtures for testing against moirs.

Every fixture name starts with ``moirs_``, so that none clashes with a project's own. The
plugin imports nothing heavy until a test asks for one of them.

- ``moirs_system``: ``moirs up`` on a free loopback port, every service ready (their
  ``moirs/{robot}/status/*`` keys), as a :class:`moirs.harness.UpProcess`; configured by
  ``@pytest.mark.moirs_system(sequence=..., only=(...), record=PATH, extra=[...])``;
- ``moirs_session``: the system's Zenoh client session;
- ``moirs_router``, ``moirs_router_session``: a bare router and a client, for a replay alone;
- ``moirs_replay``: ``moirs_replay(path, session=None, commands=False, as_robot="replay")``
  -> :class:`moirs.testing.Replay` into ``session`` (default: ``moirs_session``).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

import pytest

if TYPE_CHECKING:
    import zenoh

    from moirs.harness import UpProcess
    from moirs.testing.replay import Replay

MARKER = "moirs_system"
#: how long ``moirs_system`` waits for every service to be ready
READY_TIMEOUT_S = 180.0


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line(
        "markers",
        f"{MARKER}(sequence=None, only=(), record=None, extra=()): how the moirs_system "
        "fixture starts moirs up (the simulated arm's sequence, the services, a recording)",
    )


@pytest.fixture
def moirs_system(
    request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[UpProcess]:
    """``moirs up`` on a free loopback port, every service ready on the arm's model."""
    from moirs.harness import UpProcess

    marker = request.node.get_closest_marker(MARKER)
    options: dict[str, Any] = dict(marker.kwargs) if marker is not None else {}
    unknown = set(options) - {"sequence", "only", "record", "extra"}
    if unknown:
        raise pytest.UsageError(
            f"@pytest.mark.{MARKER}: unknown options {sorted(unknown)}; "
            "expected sequence, only, record, extra"
        )
    extra = [str(a) for a in options.get("extra", ())]
    if options.get("sequence"):
        extra += ["--sequence", str(options["sequence"])]
    record = options.get("record")
    with UpProcess(
        tmp_path_factory.mktemp("moirs-up"),
        only=tuple(options.get("only", ())),
        record=Path(record) if record is not None else None,
        extra=extra,
    ) as up:
        up.wait_ready(READY_TIMEOUT_S)
        yield up


@pytest.fixture
def moirs_session(moirs_system: UpProcess) -> zenoh.Session:
    """A Zenoh client session of ``moirs_system``'s router."""
    return moirs_system.session


@pytest.fixture
def moirs_router() -> Iterator[Any]:
    """A bare Zenoh router on a free loopback port (``.endpoint``, ``.client_config()``)."""
    from common.fabric.zenoh_conf import start_router

    with start_router() as router:
        yield router


@pytest.fixture
def moirs_router_session(moirs_router: Any) -> Iterator[zenoh.Session]:
    """A client session of ``moirs_router``."""
    import zenoh

    session = zenoh.open(moirs_router.client_config())
    yield session
    session.close()


@pytest.fixture
def moirs_replay(request: pytest.FixtureRequest) -> Iterator[Callable[..., Replay]]:
    """``moirs_replay(path, session=None, *, commands=False, as_robot="replay", topics=())``.

    A :class:`~moirs.testing.Replay` of the recording into ``session`` (default: the
    ``moirs_session`` of a ``moirs_system``), which sends nothing until the test moves its
    clock; closed after the test.
    """
    from moirs.testing.replay import Replay

    replays: list[Replay] = []

    def make(path: str | Path, session: zenoh.Session | None = None, **options: Any) -> Replay:
        if session is None:
            session = request.getfixturevalue("moirs_session")
        replay = Replay(session, path, **options)
        replays.append(replay)
        return replay

    yield make
    for replay in replays:
        replay.close()
