"""The planner service: ``main(conf, args)``.

Keys (``moirs/{robot}/...``):

- ``planner/plan`` (queryable): a :class:`PlanRequest` in, a :class:`Trajectory` or an
  :class:`ErrorReply` out; with ``execute: true`` the trajectory also goes on
  ``bus/trajectory``.
- ``scene``: clients put a :class:`Scene`; the planner answers queries with the latest.
- ``model/*``: followed. At start and after every change the planner queries ``model/*``
  (one snapshot of URDF, SRDF, limits and info, as modelgen serves them) on a worker thread
  and builds its model there. Until that model is built, or whenever ``model/info`` has
  announced a different model id, requests are refused with ``stale_model``: the planner
  never plans for a model that is not the current one. A request may also name the
  ``model_id`` it expects; another one is refused the same way.
- ``bus/joint_states``: followed, as the default start state.
"""

from __future__ import annotations

import argparse
import threading
from collections import OrderedDict

import zenoh

from common.fabric import keys
from common.fabric.exceptions import MessageError, PlanningError
from common.fabric.messages import JointState, ModelInfo, PlanRequest, Scene, Trajectory
from common.fabric.service import Service, put
from services.planner.collision import CollisionChecker, CollisionOptions
from services.planner.model import PlanningModel, load_model
from services.planner.motion import goal_from_request, options_from_request, plan_motion

__all__ = ["Planner", "add_arguments", "main"]

_CHECKERS = 4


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
        self.joint_state: JointState | None = None
        self._plan_lock = threading.Lock()  # one plan at a time: OMPL's seed is global
        self._state_lock = threading.Lock()
        self._checkers: OrderedDict[tuple[object, ...], CollisionChecker] = OrderedDict()
        self._reload = threading.Event()
        self._worker = threading.Thread(target=self._run, name="planner-model", daemon=True)

    def start(self) -> None:
        robot = self.svc.robot
        self.svc.subscribe(f"{keys.prefix(robot)}/model/**", self.on_model_sample)
        self.svc.subscribe(keys.scene(robot), self.on_scene, Scene)
        self.svc.subscribe(keys.bus_joint_states(robot), self.on_joint_state, JointState)
        self.svc.serve(keys.scene(robot), lambda _query: self.scene)
        self.svc.serve(keys.planner_plan(robot), self.on_plan, PlanRequest)
        self._reload.set()  # query the model once at start
        self._worker.start()

    # -- model ----------------------------------------------------------------------------
    def on_model_sample(self, sample: zenoh.Sample) -> None:
        if str(sample.key_expr) == keys.model_info(self.svc.robot):
            with self._state_lock:
                if sample.kind == zenoh.SampleKind.DELETE:
                    self.announced = None
                else:
                    self.announced = ModelInfo.from_json(sample.payload.to_bytes()).model_id
        self._reload.set()

    def _run(self) -> None:
        while not self.svc.stop_event.is_set():
            if not self._reload.wait(0.5):
                continue
            self._reload.clear()
            self.svc.guard("model reload", lambda _: self._load())(None)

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
            self.svc.log.info("no model published yet")
            return
        info = ModelInfo.from_json(payloads["info"])
        with self._state_lock:
            self.announced = info.model_id
            if self.model is not None and self.model.model_id == info.model_id:
                return
        srdf = payloads["srdf"].decode() if "srdf" in payloads else None
        limits = payloads["limits"].decode() if "limits" in payloads else None
        pm = load_model(payloads["urdf"].decode(), info.model_id, srdf, limits)
        if pm.joint_names != tuple(info.joint_names):
            raise MessageError(
                f"model {info.model_id}: URDF joints {pm.joint_names} differ from model/info's "
                f"{tuple(info.joint_names)}"
            )
        with self._state_lock:
            self.model = pm
        self.svc.log.info("planning for model %s (%d joints)", pm.model_id, pm.nq)

    def current_model(self, wanted: str | None = None) -> PlanningModel:
        with self._state_lock:
            pm, announced = self.model, self.announced
        if pm is None and announced is None:
            raise PlanningError("no_model", "no model yet: waiting for modelgen on model/*")
        if pm is None or pm.model_id != announced:
            raise PlanningError(
                "stale_model",
                f"model {announced} is announced and still loading (have "
                f"{pm.model_id if pm else 'none'}); retry shortly",
            )
        if wanted is not None and wanted != pm.model_id:
            raise PlanningError(
                "stale_model",
                f"request is for model {wanted}, but the current model is {pm.model_id}",
            )
        return pm

    # -- scene and state ------------------------------------------------------------------
    def on_scene(self, scene: Scene, _sample: zenoh.Sample) -> None:
        with self._state_lock:
            self.scene = scene
            self.scene_version += 1
        self.svc.log.info("scene: %d obstacles", len(scene.obstacles))

    def on_joint_state(self, state: JointState, _sample: zenoh.Sample) -> None:
        self.joint_state = state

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

    def _checker(self, pm: PlanningModel, options: CollisionOptions) -> CollisionChecker:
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
        return checker

    # -- planning -------------------------------------------------------------------------
    def on_plan(self, request: PlanRequest, _query: zenoh.Query) -> Trajectory:
        wanted = request.extra.get("model_id")
        if wanted is not None and not isinstance(wanted, str):
            raise PlanningError("bad_request", f"model_id must be a string, got {wanted!r}")
        with self._plan_lock:
            pm = self.current_model(wanted)
            options = options_from_request(request)
            goal = goal_from_request(request, pm)
            checker = self._checker(pm, options.collision)
            trajectory = plan_motion(
                pm, checker, self._start(request, pm), goal, options, ik_seed=request.seed
            )
        # The model may have changed while we planned: never hand out a stale trajectory.
        self.current_model(trajectory.model_id)
        if request.execute:
            put(self.svc.session, keys.bus_trajectory(self.svc.robot), trajectory)
            trajectory = Trajectory(
                model_id=trajectory.model_id,
                joint_names=trajectory.joint_names,
                points=trajectory.points,
                stats={**(trajectory.stats or {}), "executed": True},
            )
        stats = trajectory.stats or {}
        self.svc.log.info(
            "planned %s: %.2f s of motion, %d waypoints, in %.1f ms",
            stats.get("planner"),
            stats.get("duration_s", 0.0),
            stats.get("waypoints", 0),
            1e3 * (stats.get("planning_time_s", 0.0) + stats.get("timing_time_s", 0.0)),
        )
        return trajectory


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The planner has no flags of its own beyond the shared Zenoh ones."""


def main(conf: zenoh.Config, args: argparse.Namespace) -> None:
    with zenoh.open(conf) as session, Service(session, args.robot, "planner") as svc:
        planner = Planner(svc)
        planner.start()
        svc.wait()
