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

A service that works on the arm's model follows it with a :class:`ModelFollower`: one way,
for every service, to know the current model, to be told when a new one arrives, and to say
``loading`` while it takes it up::

    def load(model: LoadedModel | None) -> None:   # on the follower's worker thread
        if model is None:
            ...                                    # the model was withdrawn: drop yours
        else:
            build_my_model(model.urdf, model.info)  # may take seconds: "loading" meanwhile

    status = StatusReporter(svc)
    follower = ModelFollower(svc, status, on_model=load).start()
    ...
    model = follower.wait_current(timeout_s=3.0)   # in a request: the model, once loaded
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import zenoh

from common.fabric import keys
from common.fabric.exceptions import MessageError, MoirsError
from common.fabric.messages import SERVICE_STATES, ErrorReply, ModelInfo, Sequence, ServiceStatus
from common.fabric.service import Service

__all__ = ["LoadedModel", "ModelFollower", "ModelNotReady", "StatusReporter"]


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


class ModelNotReady(MoirsError):
    """No model to serve: ``kind`` ``no_model`` (there is none) or ``stale_model`` (loading)."""

    def __init__(self, kind: str, message: str) -> None:
        super().__init__(message)
        self.kind = kind


@dataclass(frozen=True)
class LoadedModel:
    """One model as modelgen serves it on ``model/*``, taken from a single snapshot.

    ``payloads`` maps a key's last chunk (``urdf``, ``srdf``, ``limits``, ``info``) to its
    bytes; ``generation`` counts the models this follower has seen, from 1.
    """

    model_id: str
    info: ModelInfo
    generation: int
    payloads: Mapping[str, bytes] = field(default_factory=dict, repr=False)

    def text(self, name: str) -> str | None:
        data = self.payloads.get(name)
        return None if data is None else data.decode()

    @property
    def urdf(self) -> str:
        return self.text("urdf") or ""

    @property
    def srdf(self) -> str | None:
        return self.text("srdf")

    @property
    def limits_yaml(self) -> str | None:
        return self.text("limits")


class ModelFollower:
    """Follows the chain (``discovery/sequence``) and its model (``model/*``) for a service.

    The *target* is the model id discovery published last (the chain as it is), or, where no
    discovery runs, the one ``model/info`` announced. When modelgen announces a new model,
    the follower fetches ``model/*`` in one snapshot on its own worker thread, reports
    ``loading`` and calls ``on_model(model)``; once that returns it reports ``ready`` on it,
    unless a newer model came meanwhile (then it takes that one: latest wins). A
    :class:`MoirsError` from ``on_model(model)`` is reported as ``fault`` with its message and
    followed by ``on_model(None)`` (the service holds no model); that model is tried again only
    when modelgen announces it again (a new ``model/info`` sample), not on every wake. A withdrawn
    model calls ``on_model(None)`` and reports ``waiting`` with modelgen's reason.

    :meth:`current` is the model to serve now, :meth:`wait_current` waits for it during a
    load, and :meth:`superseded` tells a long bring-up that it is no longer wanted.
    """

    def __init__(
        self,
        svc: Service,
        status: StatusReporter | None = None,
        *,
        on_model: Callable[[LoadedModel | None], None] | None = None,
        fetch_timeout_s: float = 2.0,
    ) -> None:
        self._svc = svc
        self._status = status
        self._on_model = on_model
        self._fetch_timeout_s = fetch_timeout_s
        robot = svc.robot
        self._info_key = keys.model_info(robot)
        self._model_key = keys.model_all(robot)
        self._chain_key = keys.discovery_sequence(robot)
        self._cond = threading.Condition()
        self._dirty = False
        self._chain_known = False
        self._chain: Sequence | None = None
        self._chain_samples = 0
        self._announced: str | None = None
        self._info_samples = 0
        # (model id, model/info samples seen) of the last on_model that raised: not retried
        # until a newer announcement (a second wake raced the first and loaded it twice)
        self._failed: tuple[str, int] | None = None
        self._no_model = "no model yet: waiting for modelgen"
        self._loaded: LoadedModel | None = None
        self._generation = 0
        self._worker = threading.Thread(
            target=self._run, name=f"{svc.name}-model-follower", daemon=True
        )

    def start(self) -> ModelFollower:
        """Subscribe, ask for the latest chain and model once, and start the worker."""
        self._svc.subscribe(self._chain_key, self._on_chain_sample)
        self._svc.subscribe(self._info_key, self._on_info_sample)
        seen = self._chain_samples
        for reply in self._svc.session.get(self._chain_key, timeout=self._fetch_timeout_s):
            if reply.ok is not None:
                chain = Sequence.from_json(reply.ok.payload.to_bytes())
                with self._cond:
                    if self._chain_samples == seen:  # no newer sample overtook the reply
                        self._chain, self._chain_known = chain, True
        self._wake()
        self._worker.start()
        return self

    # -- what a service asks -----------------------------------------------------------------
    @property
    def chain(self) -> Sequence | None:
        """Discovery's latest sequence (None: empty chain or not heard of yet)."""
        with self._cond:
            return self._chain

    def target(self) -> str | None:
        """The model id the service should serve: the chain's, else the announced one."""
        with self._cond:
            return self._target()

    def _target(self) -> str | None:
        if self._chain_known:
            return self._chain.model_id if self._chain is not None else None
        return self._announced

    def current(self, wanted: str | None = None) -> LoadedModel:
        """The loaded model if it is the target; raise :class:`ModelNotReady` otherwise."""
        with self._cond:
            return self._current(wanted)

    def _current(self, wanted: str | None) -> LoadedModel:
        target, loaded = self._target(), self._loaded
        if target is None:
            raise ModelNotReady("no_model", self._why_no_model())
        if loaded is None or loaded.model_id != target:
            have = loaded.model_id if loaded is not None else "none"
            raise ModelNotReady(
                "stale_model", f"model {target} is still loading (have {have}); retry shortly"
            )
        if wanted is not None and wanted != loaded.model_id:
            raise ModelNotReady(
                "stale_model",
                f"request is for model {wanted}, but the current model is {loaded.model_id}",
            )
        return loaded

    def _why_no_model(self) -> str:
        if self._chain_known and self._chain is None:
            return "no model: the chain is empty"
        return self._no_model

    def wait_current(self, timeout_s: float, wanted: str | None = None) -> LoadedModel:
        """:meth:`current`, waiting up to ``timeout_s`` while a model loads.

        ``no_model`` (no chain, or modelgen has no model and none is coming) is raised at
        once; ``stale_model`` after ``timeout_s`` if the load has not finished.
        """
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                try:
                    return self._current(wanted)
                except ModelNotReady as exc:
                    left = deadline - time.monotonic()
                    if exc.kind == "no_model" or left <= 0:
                        raise
                    self._cond.wait(min(left, 0.5))

    def superseded(self, model: LoadedModel | str) -> bool:
        """True once a newer model than ``model`` has been announced: stop taking it up."""
        model_id = model.model_id if isinstance(model, LoadedModel) else model
        with self._cond:
            return self._announced != model_id or self._target() not in (None, model_id)

    # -- Zenoh callbacks: note the change, wake the worker ----------------------------------
    def _on_chain_sample(self, sample: zenoh.Sample) -> None:
        chain = None
        if sample.kind == zenoh.SampleKind.PUT:
            chain = Sequence.from_json(sample.payload.to_bytes())
        with self._cond:
            self._chain, self._chain_known = chain, True
            self._chain_samples += 1
        self._wake()

    def _on_info_sample(self, sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            announced: str | None = ModelInfo.from_json(sample.payload.to_bytes()).model_id
        else:
            announced = None
        with self._cond:
            self._announced = announced
            self._info_samples += 1
        self._wake()

    def _wake(self) -> None:
        with self._cond:
            self._dirty = True
            self._cond.notify_all()

    # -- the worker --------------------------------------------------------------------------
    def _run(self) -> None:
        while not self._svc.stop_event.is_set():
            with self._cond:
                self._cond.wait_for(lambda: self._dirty, timeout=0.5)
                if not self._dirty:
                    continue
                self._dirty = False
            self._svc.guard("model follower", lambda _: self._sync())(None)

    def _fetch(self) -> LoadedModel | None:
        """One snapshot of ``model/*``; None when modelgen has none (its reason is kept)."""
        with self._cond:
            seen = self._info_samples
        payloads: dict[str, bytes] = {}
        for reply in self._svc.session.get(self._model_key, timeout=self._fetch_timeout_s):
            if reply.ok is not None:
                payloads[str(reply.ok.key_expr).rsplit("/", 1)[-1]] = reply.ok.payload.to_bytes()
            elif reply.err is not None:
                with contextlib.suppress(MessageError):  # Zenoh's own timeout: nobody answered
                    self._no_model = ErrorReply.from_json(reply.err.payload.to_bytes()).message
        if "info" not in payloads:
            return None
        info = ModelInfo.from_json(payloads["info"])
        with self._cond:
            if self._info_samples == seen:  # else a newer sample has said more; it woke us
                self._announced = info.model_id
            if self._loaded is None or self._loaded.model_id != info.model_id:
                self._generation += 1
            generation = self._generation
        return LoadedModel(info.model_id, info, generation, payloads)

    def _sync(self) -> None:
        with self._cond:
            loaded, announced, samples = self._loaded, self._announced, self._info_samples
            failed = announced is not None and self._failed == (announced, samples)
        if (loaded is None or loaded.model_id != announced) and not failed:
            fetched = self._fetch()
            if fetched is None:
                self._set_loaded(None)
                self._report()
                return
            if loaded is None or fetched.model_id != loaded.model_id:
                try:
                    self._take_up(fetched)
                except MoirsError:
                    with self._cond:
                        self._failed = (fetched.model_id, samples)
                    raise
        self._report()

    def _take_up(self, model: LoadedModel) -> None:
        if self._status is not None:
            self._status.report(
                "loading", model.model_id, f"loading {model.info.sequence or model.model_id}"
            )
        try:
            if self._on_model is not None:
                self._on_model(model)
        except MoirsError as exc:
            self._set_loaded(None, dropped=True)
            if self._status is not None:
                self._status.report("fault", model.model_id, str(exc))
            raise
        self._set_loaded(model)

    def _set_loaded(self, model: LoadedModel | None, *, dropped: bool = False) -> None:
        """``dropped``: an ``on_model`` just raised, so it hears ``None`` even with nothing
        loaded before (it may have kept part of the model it failed on)."""
        with self._cond:
            was, self._loaded = self._loaded, model
            self._cond.notify_all()
        if model is None and (was is not None or dropped) and self._on_model is not None:
            self._on_model(None)

    def _report(self) -> None:
        """Say where the service stands: ready on the target, loading it, or waiting."""
        with self._cond:
            target, loaded, chain = self._target(), self._loaded, self._chain
            no_model = self._why_no_model()
        if self._status is None:
            return
        if loaded is not None and loaded.model_id == target:
            self._status.report("ready", target, f"serving {loaded.info.sequence or target}")
        elif target is None:
            self._status.report("waiting", None, no_model)
        elif self._status.status.state == "fault" and self._status.status.model_id == target:
            return  # the fault on this model stands until a new one comes
        else:
            seq = chain.sequence if chain is not None and chain.model_id == target else target
            self._status.report("loading", target, f"waiting for modelgen's model of {seq}")
