"""The planner service: ``main(conf, args)``.

Keys (``moirs/{robot}/...``):

- ``planner/plan`` (queryable): a :class:`PlanRequest` in, a :class:`Trajectory` or an
  :class:`ErrorReply` out; with ``execute: true`` the trajectory also goes on
  ``bus/trajectory``, and the reply's ``stats`` carry the bus's answer: ``executed`` and
  ``bus`` (``accepted``, ``state``, ``reason``, ``refusal``). Queries are answered by one
  worker thread, never on Zenoh's receive path: a request may wait there for a model.
- ``scene``: clients put a :class:`Scene`; the planner answers queries with the latest.
- ``model/*``: followed. At start and after every change the planner queries ``model/*``
  (one snapshot of URDF, SRDF, limits and info, as modelgen serves them) on a worker thread
  and builds its model there. While that model is being built (``model/info`` announced an
  id the planner has not loaded yet), or while a request names a ``model_id`` the planner
  has not seen yet, the request waits, up to its ``options.model_wait`` (default 3 s); then it
  is planned for that model, or refused with ``stale_model``. The planner never plans for a
  model that is not the current one. With no model at all, ``no_model`` at once.
- ``status/planner``: the planner's :class:`ServiceStatus` (``waiting``, ``loading``,
  ``ready`` or ``fault`` on a model id), through :class:`StatusReporter`.
- ``bus/joint_states``: the newest, kept by Zenoh (:class:`~common.fabric.latest.Latest`) and
  decoded when a plan with no start needs it, as the default start state.
"""

from __future__ import annotations

import argparse
import dataclasses
import gc
import queue
import threading
import time
from collections import OrderedDict

import zenoh

from common.fabric import keys
from common.fabric.exceptions import MessageError, PlanningError
from common.fabric.latest import Latest
from common.fabric.lifecycle import StatusReporter
from common.fabric.messages import (
    JSON_ENCODING,
    Ack,
    ErrorReply,
    JointState,
    ModelInfo,
    PlanRequest,
    Scene,
)
from common.fabric.ordering import in_order
from common.fabric.service import Service
from services.actuator_bus.client import execute_on_bus
from services.planner.collision import CollisionChecker, CollisionOptions
from services.planner.model import PlanningModel, load_model
from services.planner.motion import goal_from_request, options_from_request, plan_motion_arrays
from services.planner.reply import encode_planned
from services.planner.warm import warm_up

__all__ = ["Planner", "add_arguments", "main"]

_CHECKERS = 4
#: model ids loaded before the current one that a request may still name (refused at once)
_PAST_MODELS = 64
#: plan queries waiting for the worker; more are refused (``busy``) rather than queued
_QUEUED_QUERIES = 64


class Planner:
    """State and callbacks of the planner service; one per robot."""

    def __init__(self, svc: Service, *, model_timeout_s: float = 2.0) -> None:
        self.svc = svc
        robot = svc.robot
        self.model_key = f"{keys.prefix(robot)}/model/*"
        self.model_timeout_s = model_timeout_s
        self.model: PlanningModel | None = None
        self.announced: str | None = None  # the model id model/info named last
        self.scene = Scene()
        self.scene_version = 0
        self._joint_states: Latest[JointState] | None = None  # decoded when a plan needs it
        self._plan_lock = threading.Lock()  # one plan at a time: OMPL's seed is global
        self._state_lock = threading.Lock()
        # Notified whenever the model or the announced id changes: waiting requests re-check.
        self._model_changed = threading.Condition(self._state_lock)
        self._past: OrderedDict[str, None] = OrderedDict()  # ids loaded before, oldest first
        self._checkers: OrderedDict[tuple[object, ...], CollisionChecker] = OrderedDict()
        self._reload = threading.Event()
        self._worker = threading.Thread(target=self._run, name="planner-model", daemon=True)
        self._queries: queue.Queue[zenoh.Query] = queue.Queue(_QUEUED_QUERIES)
        self._answerer = threading.Thread(target=self._answer, name="planner-plan", daemon=True)
        self.status: StatusReporter | None = None

    def start(self) -> None:
        robot = self.svc.robot
        self.status = StatusReporter(self.svc)
        self.svc.subscribe(f"{keys.prefix(robot)}/model/**", self.on_model_sample)
        # Not a callback per joint state (100-250 Hz): Zenoh keeps the newest, decoded per plan.
        self._joint_states = self.svc.track(
            Latest(self.svc.session, keys.bus_joint_states(robot), JointState)
        )
        # a put or a query (answered with an Ack); a query with no payload gets the scene
        # Ordered: a scene put right before a plan query is in force for that plan (both run
        # on Zenoh's receiving thread, in arrival order, and both are quick: the plan is only
        # queued there).
        self.svc.command(
            keys.scene(robot), self.take_scene, Scene, current=lambda: self.scene, ordered=True
        )
        plan_key = keys.planner_plan(robot)
        self.svc.track(
            self.svc.session.declare_queryable(
                plan_key,
                in_order(self.svc.guard(f"query on {plan_key}", self._enqueue)),
                complete=True,
            )
        )
        self._reload.set()  # query the model once at start
        self._worker.start()
        self._answerer.start()

    # -- queries --------------------------------------------------------------------------
    def _enqueue(self, query: zenoh.Query) -> None:
        # Planning takes milliseconds and a request may wait seconds for a model: neither
        # may hold Zenoh's receive path, which also brings the model the request waits for.
        try:
            self._queries.put_nowait(query)
        except queue.Full:
            busy = ErrorReply(
                "internal", f"the planner is busy: {_QUEUED_QUERIES} requests queued; retry"
            )
            query.reply_err(busy.to_json(), encoding=zenoh.Encoding(JSON_ENCODING))
            query.drop()

    def _answer(self) -> None:
        key = keys.planner_plan(self.svc.robot)
        while not self.svc.stop_event.is_set():
            try:
                query = self._queries.get(timeout=0.5)
            except queue.Empty:
                continue
            try:
                self.svc.answer(query, key, self.on_plan, PlanRequest)
            finally:
                query.drop()  # the reply is final now, not when Python collects the query

    # -- model ----------------------------------------------------------------------------
    def on_model_sample(self, sample: zenoh.Sample) -> None:
        if str(sample.key_expr) == keys.model_info(self.svc.robot):
            with self._state_lock:
                if sample.kind == zenoh.SampleKind.DELETE:
                    self.announced = None
                else:
                    self.announced = ModelInfo.from_json(sample.payload.to_bytes()).model_id
                self._model_changed.notify_all()
            self._report()
        self._reload.set()

    def _run(self) -> None:
        # Compiled loops first, before any model: a model that arrives later is then ready in
        # the time it takes to build it (issue 23).
        self.svc.guard("warm-up", _warm_up)(None)
        while not self.svc.stop_event.is_set():
            if not self._reload.wait(0.5):
                continue
            self._reload.clear()
            self.svc.guard("model reload", lambda _: self._load_or_fault())(None)

    def _load_or_fault(self) -> None:
        try:
            self._load()
        except Exception as exc:
            if self.status is not None:
                self.status.report("fault", self.announced, f"model load failed: {exc}")
            raise

    def _report(self) -> None:
        """Put the status of the model now in force (a no-op when it did not change)."""
        if self.status is None:
            return
        with self._state_lock:
            pm, announced = self.model, self.announced
        if announced is None:
            self.status.report("waiting", None, "no model published yet")
        elif pm is None or pm.model_id != announced:
            self.status.report("loading", announced, "building the planning model")
        else:
            self.status.report("ready", announced)

    def _load(self) -> None:
        payloads: dict[str, bytes] = {}
        for reply in self.svc.session.get(self.model_key, timeout=self.model_timeout_s):
            if reply.ok is not None:
                suffix = str(reply.ok.key_expr).rsplit("/", 1)[-1]
                payloads[suffix] = reply.ok.payload.to_bytes()
        if "info" not in payloads or "urdf" not in payloads:
            with self._state_lock:
                self.model = None
                self.announced = None
                self._model_changed.notify_all()
            self._report()
            self.svc.log.info("no model published yet")
            return
        info = ModelInfo.from_json(payloads["info"])
        with self._state_lock:
            self.announced = info.model_id
            self._model_changed.notify_all()
            if self.model is not None and self.model.model_id == info.model_id:
                loaded = True
            else:
                loaded = False
        self._report()
        if loaded:
            return
        t0 = time.perf_counter()
        srdf = payloads["srdf"].decode() if "srdf" in payloads else None
        limits = payloads["limits"].decode() if "limits" in payloads else None
        pm = load_model(payloads["urdf"].decode(), info.model_id, srdf, limits)
        pm = dataclasses.replace(pm, rest_pose_rad=_rest_pose(info, pm.nq))
        if pm.joint_names != tuple(info.joint_names):
            raise MessageError(
                f"model {info.model_id}: URDF joints {pm.joint_names} differ from model/info's "
                f"{tuple(info.joint_names)}"
            )
        with self._state_lock:
            if self.model is not None:
                self._past[self.model.model_id] = None
                while len(self._past) > _PAST_MODELS:
                    self._past.popitem(last=False)
            self._past.pop(pm.model_id, None)
            self.model = pm
            self._model_changed.notify_all()
        _freeze_long_lived()
        self._report()
        self.svc.log.info(
            "planning for model %s (%d joints), built in %.0f ms",
            pm.model_id,
            pm.nq,
            1e3 * (time.perf_counter() - t0),
        )

    def current_model(self, wanted: str | None = None, wait_s: float = 0.0) -> PlanningModel:
        """The model to plan for: the loaded one, if it is the announced one (and ``wanted``).

        Waits up to ``wait_s`` while a model is loading, or for a ``wanted`` id not seen yet
        (it may be announced any moment); refuses at once with ``no_model`` when there is no
        model at all and none is named, and with ``stale_model`` a ``wanted`` id that was
        current before."""
        deadline = time.monotonic() + wait_s
        with self._state_lock:
            while True:
                pm, announced = self.model, self.announced
                if pm is None and announced is None and wanted is None:
                    raise PlanningError("no_model", "no model yet: waiting for modelgen on model/*")
                if wanted is not None and wanted in self._past:
                    raise PlanningError(
                        "stale_model",
                        f"request is for model {wanted}, but the current model is {announced}",
                    )
                loading = pm is None or pm.model_id != announced
                if pm is not None and not loading and wanted in (None, pm.model_id):
                    return pm
                left = deadline - time.monotonic()
                if left <= 0.0:
                    break
                self._model_changed.wait(left)
        if loading and announced is None:
            # withdrawn: the chain went empty (or is being re-enumerated) since the request
            raise PlanningError(
                "stale_model",
                f"the model was withdrawn after {wait_s:.1f} s (the chain is empty or being "
                f"enumerated again; had {pm.model_id if pm else 'none'}); retry once it is back",
            )
        if loading:
            raise PlanningError(
                "stale_model",
                f"model {announced} is announced and still loading after {wait_s:.1f} s (have "
                f"{pm.model_id if pm else 'none'}); retry shortly",
            )
        if pm is None:
            raise PlanningError(
                "no_model", f"no model after {wait_s:.1f} s (the request is for model {wanted})"
            )
        raise PlanningError(
            "stale_model",
            f"request is for model {wanted}, but the current model is {pm.model_id}",
        )

    # -- scene and state ------------------------------------------------------------------
    def on_scene(self, scene: Scene, _sample: zenoh.Sample | None) -> None:
        # Validated whole before it replaces the current scene; a plan names the version it
        # used in stats.scene_version (issue 14).
        with self._state_lock:
            self.scene = scene
            self.scene_version += 1
            version = self.scene_version
        self.svc.log.info("scene version %d: %d obstacles", version, len(scene.obstacles))

    def take_scene(self, scene: Scene) -> Ack:
        """``scene`` as a command: plans avoid it from now on; the Ack names its version."""
        self.on_scene(scene, None)
        return Ack("accepted", details={"scene_version": self.scene_version})

    @property
    def joint_state(self) -> JointState | None:
        """The last joint state the bus put (``None`` before the first, or before start)."""
        return None if self._joint_states is None else self._joint_states.get()

    def _start(self, request: PlanRequest, pm: PlanningModel) -> list[float]:
        if request.start is not None:
            return list(request.start)
        state = self.joint_state
        if state is None:
            raise PlanningError(
                "bad_request",
                f"no start given and nothing on {keys.bus_joint_states(self.svc.robot)} yet",
            )
        by_name = dict(zip(state.name, state.position, strict=True))
        missing = [n for n in pm.joint_names if n not in by_name]
        if missing:
            raise PlanningError(
                "bad_request",
                f"the last joint state lacks joints {missing} of model {pm.model_id}; give a start",
            )
        return [by_name[n] for n in pm.joint_names]

    def _checker(
        self, pm: PlanningModel, options: CollisionOptions
    ) -> tuple[CollisionChecker, int]:
        """The collision checker of the current scene, and that scene's version."""
        with self._state_lock:
            scene, version = self.scene, self.scene_version
        key = (pm.model_id, id(pm), version, options)
        checker = self._checkers.get(key)
        if checker is None:
            checker = CollisionChecker(pm, scene, options)
            self._checkers[key] = checker
            while len(self._checkers) > _CHECKERS:
                self._checkers.popitem(last=False)
        self._checkers.move_to_end(key)
        return checker, version

    # -- planning -------------------------------------------------------------------------
    def on_plan(self, request: PlanRequest, _query: zenoh.Query) -> tuple[bytes, str]:
        wanted = request.extra.get("model_id")
        if wanted is not None and not isinstance(wanted, str):
            raise PlanningError("bad_request", f"model_id must be a string, got {wanted!r}")
        options = options_from_request(request)  # a bad request is refused before any wait
        pm = self.current_model(wanted, options.model_wait_s)
        with self._plan_lock:
            goal = goal_from_request(request, pm)
            checker, scene_version = self._checker(pm, options.collision)
            motion = plan_motion_arrays(
                pm, checker, self._start(request, pm), goal, options, ik_seed=request.seed
            )
        stats = {**motion.stats, "scene_version": scene_version}
        # The model may have changed while we planned: never hand out a stale trajectory.
        self.current_model(motion.model_id)
        if request.execute:
            # The reply says what the bus said: accepted, or refused and why (issue 11).
            answer = execute_on_bus(self.svc.session, self.svc.robot, motion.trajectory(stats))
            if not answer.accepted:
                self.svc.log.warning("the actuator bus refused the plan: %s", answer.reason)
            stats = {**stats, "executed": answer.accepted, "bus": answer.to_dict()}
        self.svc.log.info(
            "planned %s: %.2f s of motion, %d waypoints, in %.1f ms",
            stats.get("planner"),
            stats.get("duration_s", 0.0),
            stats.get("waypoints", 0),
            1e3 * (stats.get("planning_time_s", 0.0) + stats.get("timing_time_s", 0.0)),
        )
        # Written from the arrays: the full jsonschema walk of a Trajectory costs 5-15 ms.
        return encode_planned(motion, stats)


def _warm_up(_: object) -> None:
    warm_up()
    _freeze_long_lived()


def _freeze_long_lived() -> None:
    """Move every object alive now out of the garbage collector's sight (``gc.freeze``).

    The imports, numba's loaded code and a model are about 190,000 objects, and a full
    collection walks them all: 100-180 ms here, inside whichever plan request triggered it
    (a plan allocates enough to trigger one every ~100 requests). Frozen, they are never
    walked again; reference counting still frees them. No ``gc.collect()`` first: that is
    the same 100-180 ms, and a model load should be ready sooner."""
    gc.freeze()


def _rest_pose(info: ModelInfo, nq: int) -> tuple[float, ...] | None:
    """``clearance.rest_pose_rad`` of model/info, when modelgen gives one (issue 12)."""
    clearance = info.extra.get("clearance")
    rest = clearance.get("rest_pose_rad") if isinstance(clearance, dict) else None
    if isinstance(rest, list) and len(rest) == nq:
        return tuple(float(v) for v in rest)
    return None


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The planner has no flags of its own beyond the shared Zenoh ones."""


def main(conf: zenoh.Config, args: argparse.Namespace) -> None:
    with zenoh.open(conf) as session, Service(session, args.robot, "planner") as svc:
        planner = Planner(svc)
        planner.start()
        svc.wait()
