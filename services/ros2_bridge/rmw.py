"""rmw_zenoh's wire format on a moirs Zenoh session: a ROS 2 node, its publishers and subscribers.

What a ROS 2 node on rmw_zenoh (Jazzy) sees, built with zenoh-ros2-sdk's key, entity,
attachment and QoS helpers (the conventions of rmw_zenoh's design.md), on *our* session, so
that the bridge is one client of the moirs router like every other service:

- data on ``<domain>/<topic>/<dds type>/<RIHS01 hash>``, CDR payloads, encoding
  ``application/cdr``;
- each sample carries the attachment: sequence number (i64), source timestamp (ns, i64) and
  the publisher's 16-byte GID;
- liveliness tokens ``@ros2_lv/<domain>/<zid>/<node id>/<entity id>/<NN|MP|MS>/...`` so that
  ``ros2 node list`` / ``ros2 topic list -t`` see the node and its topics;
- a transient-local publisher is a Zenoh advanced publisher with a cache (what rmw_zenoh
  uses), so late joiners query ``<key>/@adv/pub/<zid>/**`` and get the last samples.
"""

from __future__ import annotations

import contextlib
import itertools
import threading
import time
import uuid
from collections.abc import Callable
from typing import Any

import zenoh
import zenoh.ext
from zenoh_ros2_sdk.attachment import Attachment
from zenoh_ros2_sdk.entity import EndpointEntity, EntityKind, NodeEntity
from zenoh_ros2_sdk.keyexpr import (
    endpoint_liveliness_keyexpr,
    node_liveliness_keyexpr,
    topic_keyexpr,
)
from zenoh_ros2_sdk.qos import QosDurability, QosProfile
from zenoh_ros2_sdk.utils import ros2_to_dds_type

from services.ros2_bridge import interfaces

__all__ = [
    "CDR_ENCODING",
    "RosNode",
    "RosPublisher",
    "RosResponder",
    "RosServiceServer",
    "RosSubscriber",
    "check_domain",
]

CDR_ENCODING = "application/cdr"
#: ROS 2's default QoS (reliable, volatile, keep last 10) and the latched one
VOLATILE = QosProfile()
LATCHED = QosProfile(durability=QosDurability.TRANSIENT_LOCAL, history_depth=1)
#: domain ids ROS 2 accepts (rmw_zenoh takes the ROS_DOMAIN_ID range of DDS)
MAX_DOMAIN = 232


def check_domain(domain: int) -> int:
    if isinstance(domain, bool) or not isinstance(domain, int) or not 0 <= domain <= MAX_DOMAIN:
        raise ValueError(f"ROS 2 domain id must be an integer in 0..{MAX_DOMAIN}, got {domain!r}")
    return domain


class RosPublisher:
    """Publishes CDR samples of one type on one topic, with rmw_zenoh's attachment."""

    def __init__(self, node: RosNode, topic: str, msgtype: str, qos: QosProfile) -> None:
        self.topic = topic
        self.msgtype = msgtype
        self.gid = uuid.uuid4().bytes
        self.key = topic_keyexpr(
            node.domain, topic, ros2_to_dds_type(msgtype), interfaces.type_hash(msgtype)
        )
        self._token = node.declare_endpoint(EntityKind.PUBLISHER, topic, msgtype, qos, self.gid)
        self._sequence = itertools.count(1)
        self._lock = threading.Lock()
        self._publisher: Any
        if qos.durability == QosDurability.TRANSIENT_LOCAL:
            self._publisher = zenoh.ext.declare_advanced_publisher(
                node.session,
                self.key,
                encoding=zenoh.Encoding(CDR_ENCODING),
                cache=zenoh.ext.CacheConfig(qos.history_depth),
                publisher_detection=True,
            )
        else:
            self._publisher = node.session.declare_publisher(
                self.key,
                encoding=zenoh.Encoding(CDR_ENCODING),
                congestion_control=zenoh.CongestionControl.BLOCK,
            )

    def put_cdr(self, data: bytes) -> None:
        with self._lock:  # sequence numbers in publication order, as rmw_zenoh's
            attachment = Attachment(next(self._sequence), time.time_ns(), self.gid).to_bytes()
            self._publisher.put(data, attachment=attachment)

    def publish(self, message: Any) -> None:
        self.put_cdr(interfaces.serialize(message, self.msgtype))

    def undeclare(self) -> None:
        with contextlib.suppress(zenoh.ZError):
            self._publisher.undeclare()
            self._token.undeclare()


class RosSubscriber:
    """Calls ``callback(message, sample)`` for each CDR sample of one type on one topic."""

    def __init__(
        self,
        node: RosNode,
        topic: str,
        msgtype: str,
        callback: Callable[[Any, zenoh.Sample], None],
        qos: QosProfile = VOLATILE,
    ) -> None:
        self.topic = topic
        self.msgtype = msgtype
        self.key = topic_keyexpr(
            node.domain, topic, ros2_to_dds_type(msgtype), interfaces.type_hash(msgtype)
        )
        self._token = node.declare_endpoint(
            EntityKind.SUBSCRIPTION, topic, msgtype, qos, uuid.uuid4().bytes
        )

        def on_sample(sample: zenoh.Sample) -> None:
            callback(interfaces.deserialize(sample.payload.to_bytes(), msgtype), sample)

        self._subscriber = node.session.declare_subscriber(self.key, node.guard(on_sample))

    def undeclare(self) -> None:
        with contextlib.suppress(zenoh.ZError):
            self._subscriber.undeclare()
            self._token.undeclare()


class RosResponder:
    """The reply to one service request; :meth:`send` may be called later, from any thread.

    The reply carries rmw_zenoh's attachment with the request's sequence number and the
    client's GID (how a client matches replies to requests) and a new timestamp.
    """

    def __init__(self, server: RosServiceServer, query: zenoh.Query, request: Attachment) -> None:
        self._server = server
        self._query = query
        self._request = request
        self._lock = threading.Lock()
        self.sent = False

    def send(self, response: Any) -> None:
        with self._lock:
            if self.sent:
                return
            self.sent = True
            attachment = Attachment(self._request.sequence_id, time.time_ns(), self._request.gid)
            data = interfaces.serialize(response, f"{self._server.srvtype}_Response")
            with contextlib.suppress(zenoh.ZError):  # the client gave up: nothing to tell
                self._query.reply(
                    self._server.key,
                    data,
                    encoding=zenoh.Encoding(CDR_ENCODING),
                    attachment=attachment.to_bytes(),
                )
            self._query.drop()


class RosServiceServer:
    """Serves one ROS 2 service: ``handler(request, responder)`` for each request.

    A queryable on ``<domain>/<service>/<dds type>/<hash>`` (rmw_zenoh's service key, with
    the service type's hash) and an ``SS`` liveliness token. A request without rmw_zenoh's
    attachment, or whose payload does not decode, gets an error reply.
    """

    def __init__(
        self,
        node: RosNode,
        name: str,
        srvtype: str,
        handler: Callable[[Any, RosResponder], None],
    ) -> None:
        self.name = name
        self.srvtype = srvtype
        self.key = topic_keyexpr(
            node.domain, name, ros2_to_dds_type(srvtype), interfaces.type_hash(srvtype)
        )
        self._token = node.declare_endpoint(
            EntityKind.SERVICE, name, srvtype, VOLATILE, uuid.uuid4().bytes
        )

        def on_query(query: zenoh.Query) -> None:
            try:
                if query.attachment is None or query.payload is None:
                    raise ValueError("a request needs a CDR payload and rmw_zenoh's attachment")
                attachment = Attachment.from_bytes(query.attachment.to_bytes())
                request = interfaces.deserialize(query.payload.to_bytes(), f"{srvtype}_Request")
            except Exception as exc:
                query.reply_err(f"{name}: bad request: {exc}".encode())
                query.drop()
                raise
            handler(request, RosResponder(self, query, attachment))

        self._queryable = node.session.declare_queryable(
            self.key, node.guard(on_query), complete=True
        )

    def undeclare(self) -> None:
        with contextlib.suppress(zenoh.ZError):
            self._queryable.undeclare()
            self._token.undeclare()


class RosNode:
    """One ROS 2 node (``/<namespace>/<name>``) on a Zenoh session, with its graph tokens.

    ``guard`` wraps subscriber callbacks (a moirs :class:`~common.fabric.service.Service`
    passes its own, so a bad sample is logged and counted, never fatal).
    """

    _node_ids = itertools.count()

    def __init__(
        self,
        session: zenoh.Session,
        name: str,
        *,
        domain: int = 0,
        namespace: str = "/",
        guard: Callable[[Callable[[Any], None]], Callable[[Any], None]] = lambda f: f,
    ) -> None:
        self.session = session
        self.domain = check_domain(domain)
        self.guard = guard
        self._entity_ids = itertools.count(1)
        self.entity = NodeEntity(
            domain_id=self.domain,
            session_id=str(session.info.zid()),
            node_id=next(RosNode._node_ids),
            node_name=name,
            namespace=namespace,
        )
        self._liveliness = session.liveliness()
        self._token = self._liveliness.declare_token(node_liveliness_keyexpr(self.entity))
        self._endpoints: list[RosPublisher | RosSubscriber | RosServiceServer] = []

    def declare_endpoint(
        self, kind: EntityKind, topic: str, msgtype: str, qos: QosProfile, gid: bytes
    ) -> zenoh.LivelinessToken:
        endpoint = EndpointEntity(
            node=self.entity,
            entity_id=next(self._entity_ids),
            kind=kind,
            name=topic,
            dds_type_name=ros2_to_dds_type(msgtype),
            type_hash=interfaces.type_hash(msgtype),
            qos=qos.encode(),
            gid=gid,
        )
        return self._liveliness.declare_token(endpoint_liveliness_keyexpr(endpoint))

    def publisher(self, topic: str, msgtype: str, qos: QosProfile = VOLATILE) -> RosPublisher:
        pub = RosPublisher(self, topic, msgtype, qos)
        self._endpoints.append(pub)
        return pub

    def subscriber(
        self, topic: str, msgtype: str, callback: Callable[[Any, zenoh.Sample], None]
    ) -> RosSubscriber:
        sub = RosSubscriber(self, topic, msgtype, callback)
        self._endpoints.append(sub)
        return sub

    def service(
        self, name: str, srvtype: str, handler: Callable[[Any, RosResponder], None]
    ) -> RosServiceServer:
        server = RosServiceServer(self, name, srvtype, handler)
        self._endpoints.append(server)
        return server

    def close(self) -> None:
        for endpoint in reversed(self._endpoints):
            endpoint.undeclare()
        self._endpoints.clear()
        with contextlib.suppress(zenoh.ZError):
            self._token.undeclare()

    def __enter__(self) -> RosNode:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()
