"""The modelgen service: ``main(conf, args)``.

Sequences arrive on a Zenoh callback thread; the model is built on one worker thread so
that a burst of plug events costs one build of the newest sequence, not one per event
("latest wins"). A new model replaces the old one in a single :meth:`LatestValues.publish`,
so a query on ``model/*`` never mixes two models, and every payload names its model id.

A sequence that gets no model (an arm refused at assembly because it has no collision-free
pose, or any other build error) withdraws the current one: ``model/*`` is deleted, so that
nothing stays stale, and a query on it gets a ``no_model`` error that says why.

modelgen reports on ``status/modelgen`` (:class:`~common.fabric.lifecycle.StatusReporter`):
``loading`` the model id of a sequence while it builds it, ``ready`` on it once published,
``fault`` with the reason when the sequence gets no model, ``waiting`` while the chain is empty.
"""

from __future__ import annotations

import argparse
import collections
import threading
import time
from dataclasses import dataclass

import zenoh

from common.fabric import keys
from common.fabric.exceptions import MoirsError
from common.fabric.lifecycle import StatusReporter
from common.fabric.messages import JSON_ENCODING, ErrorReply, Sequence
from common.fabric.service import LatestValues, Service, request
from common.fabric.validation import encode_json, validate
from common.model.sequence import Sequence as ParsedSequence
from common.model.sequence import format_sequence, model_id, parse_sequence

__all__ = ["ModelCache", "Modelgen", "PublishedModel", "add_arguments", "main"]

XML = "application/xml"
YAML = "application/yaml"


@dataclass(frozen=True)
class PublishedModel:
    """What modelgen publishes for one model id. Payloads are ready to put."""

    model_id: str
    sequence: str
    urdf: str
    srdf: str
    info_json: bytes
    limits_yaml: str
    build_time_s: float


def build_published(seq: ParsedSequence, robot: str) -> PublishedModel:
    """Build the whole model of a sequence (issue 3's ``build_complete_model``)."""
    from common.model.model import build_complete_model

    t0 = time.perf_counter()
    model = build_complete_model(seq, name=robot)
    info = dict(model.info)
    info.setdefault("model_id", model_id(seq))
    info.setdefault("sequence", format_sequence(seq))
    return PublishedModel(
        model_id=str(info["model_id"]),
        sequence=str(info["sequence"]),
        urdf=model.urdf,
        srdf=model.srdf,
        info_json=_checked_info(info),
        limits_yaml=model.limits_yaml,
        build_time_s=time.perf_counter() - t0,
    )


def _checked_info(info: dict[str, object]) -> bytes:
    # Validate before sending, so that modelgen never puts what a client would reject.
    validate("model_info", info)
    return bytes(encode_json(info, "moirs.ModelInfo"))


class ModelValues(LatestValues):
    """The model keys; when withdrawn, queries learn why there is no model."""

    def withdraw(self, message: str) -> list[str]:
        """Delete every model key; queries then get ``no_model`` with ``message``."""
        with self._lock:
            self._empty = ErrorReply("no_model", message)
        return self.clear()


class ModelCache:
    """Least-recently-used cache of published models, by model id."""

    def __init__(self, capacity: int = 32) -> None:
        self.capacity = capacity
        self._items: collections.OrderedDict[str, PublishedModel] = collections.OrderedDict()

    def get(self, key: str) -> PublishedModel | None:
        item = self._items.get(key)
        if item is not None:
            self._items.move_to_end(key)
        return item

    def put(self, item: PublishedModel) -> None:
        self._items[item.model_id] = item
        self._items.move_to_end(item.model_id)
        while len(self._items) > self.capacity:
            self._items.popitem(last=False)


class Modelgen:
    """Turns sequences into published models; one instance per robot."""

    def __init__(self, svc: Service) -> None:
        self.svc = svc
        robot = svc.robot
        self.keys = {
            "urdf": keys.model_urdf(robot),
            "srdf": keys.model_srdf(robot),
            "info": keys.model_info(robot),
            "limits": keys.model_limits(robot),
        }
        self.latest = ModelValues(
            svc, keys.model_all(robot), empty_message="no model yet: no sequence received"
        )
        self.cache = ModelCache()
        self.status = StatusReporter(svc)
        self.current: PublishedModel | None = None
        #: why the last sequence got no model (None: it got one)
        self.refusal: str | None = None
        self._pending: str | None = None
        self._wake = threading.Condition()
        self._worker = threading.Thread(target=self._run, name="modelgen-build", daemon=True)

    def start(self) -> None:
        self._worker.start()

    def submit(self, sequence_text: str) -> None:
        with self._wake:
            self._pending = sequence_text
            self._wake.notify()

    def on_sample(self, sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.DELETE:
            # Discovery deletes the sequence when the chain is empty: there is no arm.
            self.submit("")
            return
        self.submit(Sequence.from_json(sample.payload.to_bytes()).sequence)

    def _run(self) -> None:
        while not self.svc.stop_event.is_set():
            with self._wake:
                self._wake.wait_for(lambda: self._pending is not None, timeout=0.5)
                text, self._pending = self._pending, None
            if text is not None:
                self.svc.guard(f"sequence {text!r}", self._build_and_publish)(text)

    def _withdraw(self, message: str) -> list[str]:
        self.current, self.refusal = None, message
        return self.latest.withdraw(message)

    def _build_and_publish(self, text: str) -> None:
        if not text.strip():
            self.status.report("waiting", None, "no model: the chain is empty")
            if self._withdraw("no model: the chain is empty"):
                self.svc.log.warning("chain is empty: model withdrawn until a module is plugged")
            return
        wanted: str | None = None
        try:
            seq = parse_sequence(text)
            wanted = model_id(seq)
            model = self.cache.get(wanted)
            if model is None:
                self.status.report("loading", wanted, f"building {format_sequence(seq)}")
                model = build_published(seq, self.svc.robot)
                self.cache.put(model)
                self.svc.log.info(
                    "built %s (%s) in %.1f ms",
                    model.sequence,
                    model.model_id,
                    model.build_time_s * 1e3,
                )
        except Exception as exc:
            # Never keep the old arm's model for a chain that is no longer that arm.
            why = str(exc) if isinstance(exc, MoirsError) else f"{type(exc).__name__}: {exc}"
            self._withdraw(f"no model for {text!r}: {why}")
            self.status.report("fault", wanted, f"no model for {text!r}: {why}")
            self.svc.log.error("no model for %r (model withdrawn): %s", text, why)
            if not isinstance(exc, MoirsError):
                raise  # a bug: the guard logs the traceback
            return
        self.refusal = None
        if self.current is not None and self.current.model_id == model.model_id:
            self._ready(model)
            return
        self.current = model
        self.latest.publish(
            {
                # URDF and SRDF first, info last: a client that waits for the info has the rest.
                self.keys["urdf"]: (model.urdf, XML),
                self.keys["srdf"]: (model.srdf, XML),
                self.keys["limits"]: (model.limits_yaml, YAML),
                self.keys["info"]: (model.info_json, JSON_ENCODING),
            }
        )
        self._ready(model)

    def _ready(self, model: PublishedModel) -> None:
        self.status.report(
            "ready", model.model_id, f"serving {model.sequence}", build_time_s=model.build_time_s
        )


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--sequence",
        help="publish the model of this sequence at start, without waiting for discovery",
    )


def main(conf: zenoh.Config, args: argparse.Namespace) -> None:
    # Import the model stack (pinocchio, coal) before coming up, not on the first sequence.
    import common.model.model  # noqa: F401

    with zenoh.open(conf) as session, Service(session, args.robot, "modelgen") as svc:
        gen = Modelgen(svc)
        gen.start()
        svc.subscribe(keys.discovery_sequence(args.robot), gen.on_sample)
        if args.sequence:
            gen.submit(args.sequence)
        else:
            # Discovery may have published before we came up: ask for its latest.
            try:
                latest = request(session, keys.discovery_sequence(args.robot), Sequence)
                gen.submit(latest.sequence)
            except MoirsError as exc:
                svc.log.info("no sequence yet (%s); waiting for discovery", exc)
                gen.status.report("waiting", None, "no sequence from discovery yet")
        svc.wait()
