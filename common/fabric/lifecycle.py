"""Each service's state on the current model, on ``moirs/{robot}/status/{service}``.

Every service says, on its own status key, which model it serves and whether it is
``waiting`` (no model yet), ``loading``, ``ready`` or in ``fault``, since when and why. One
reporter per service::

    with zenoh.open(conf) as session, Service(session, args.robot, "planner") as svc:
        status = StatusReporter(svc)            # puts "waiting" at once
        status.report("loading", model_id)      # a new model arrived
        status.report("ready", model_id)        # serving it now
        status.refresh(planned=12)              # same state, new figures (rate-limited)

``moirs status`` and ``moirs up`` read these keys; "ready" for the whole system means every
service is ``ready`` on the model id that discovery published last (docs/architecture.md).
"""

from __future__ import annotations

import threading
import time
from typing import Any

from common.fabric import keys
from common.fabric.messages import SERVICE_STATES, ServiceStatus
from common.fabric.service import Service

__all__ = ["StatusReporter"]


class StatusReporter:
    """Puts a service's :class:`ServiceStatus` on change, and answers queries for the latest."""

    #: :meth:`refresh` puts at most once per this many seconds
    REFRESH_PERIOD_S = 1.0

    def __init__(self, svc: Service) -> None:
        self._svc = svc
        self.key = keys.service_status(svc.robot, svc.name)
        self._latest = svc.latest(
            self.key, empty_kind="internal", empty_message=f"{svc.name} has no status yet"
        )
        self._lock = threading.Lock()
        self._status: ServiceStatus | None = None
        self._last_put_s = 0.0
        self.report("waiting", None, "no model yet")

    @property
    def status(self) -> ServiceStatus:
        """The last status reported."""
        assert self._status is not None  # set in __init__
        return self._status

    def report(self, state: str, model_id: str | None, reason: str = "", **details: Any) -> None:
        """Say that the service is now ``state`` on ``model_id``, and why.

        Puts only when (state, model_id, reason) changed; ``details`` ride along (and are kept
        when none are given). ``since_ns`` stays that of the first report of this state.
        """
        if state not in SERVICE_STATES:
            raise ValueError(f"service state {state!r} is not one of {', '.join(SERVICE_STATES)}")
        with self._lock:
            old = self._status
            same = old is not None and (old.state, old.model_id, old.reason) == (
                state,
                model_id,
                reason,
            )
            if same and not details:
                return
            since_ns = old.since_ns if same and old is not None else time.time_ns()
            kept = dict(old.details) if old is not None and not details else details
            self._status = ServiceStatus(
                self._svc.name, state, model_id, since_ns, reason, details=kept
            )
            self._put()

    def refresh(self, **details: Any) -> None:
        """Same state, new figures: put at most once per :attr:`REFRESH_PERIOD_S`."""
        with self._lock:
            old = self.status
            self._status = ServiceStatus(
                old.service, old.state, old.model_id, old.since_ns, old.reason, details=details
            )
            if time.monotonic() - self._last_put_s >= self.REFRESH_PERIOD_S:
                self._put()

    def _put(self) -> None:
        self._last_put_s = time.monotonic()
        self._latest.publish({self.key: self.status})
