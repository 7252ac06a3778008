"""The router's ACL, generated from one table of who owns which key (design.md §3).

:data:`KEY_TABLE` lists, for each key of :mod:`common.fabric.keys`, the roles
(:data:`common.fabric.certs.ROLES`) that may write it (put and delete), serve it (declare
a queryable and reply) and query it. :func:`acl_config` turns the table into Zenoh's
``access_control`` section: default deny, one subject per role matched by its certificate's
common name, and per role an ingress rule for each of its rights. The router checks every
message a client sends against it; whatever is not allowed is dropped, silently for puts
and with no answer for queries.

Everybody authenticated may subscribe to, and be sent, anything under ``moirs/**``, query
the state keys, declare its own liveliness token, and put ``bus/stop``: an emergency stop
must never need the right certificate. The viewer and the recorder may do nothing else.
The operator may also write anything of the robot ``replay`` (where ``moirs replay``
publishes by default).

ROS 2 (``moirs ros2``, rmw_zenoh's key space, :data:`ROS2_DOMAIN` only): everybody may
subscribe to and query its data keys and announce itself in the ROS 2 graph, as a ROS 2 node
does; only the operator (the bridge runs as operator) may publish or serve there. What a ROS 2
client sends on ``/moirs/joint_trajectory`` still reaches the arm only through the bridge, as a
``bus/trajectory`` put that the actuator bus checks.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from common.fabric import keys
from common.fabric.certs import ROLES

__all__ = [
    "KEY_TABLE",
    "REPLAY_ROBOT",
    "ROS2_DATA",
    "ROS2_DOMAIN",
    "ROS2_GRAPH",
    "STATUS_ROLES",
    "KeyRights",
    "acl_config",
    "acl_table_markdown",
    "rights_of",
    "zenohd_config",
]

_ROBOT = "ROBOT"
EVERYONE = ROLES


def _any_robot(key_of: Callable[[str], str]) -> str:
    """The key of ``key_of`` for every robot: ``moirs/*/...``."""
    return key_of(_ROBOT).replace(f"/{_ROBOT}/", "/*/", 1)


def _token(service: str) -> Callable[[str], str]:
    return lambda robot: keys.alive(robot, service)


def _status(service: str) -> Callable[[str], str]:
    return lambda robot: keys.service_status(robot, service)


#: the role (certificate) of each service that reports on ``status/{service}``
STATUS_ROLES = {
    "discovery": "discovery",
    "modelgen": "modelgen",
    "planner": "planner",
    "actuator_bus": "actuator-bus",
    "sim": "sim",
    "recorder": "recorder",
    "viewer": "viewer",
    "foxglove": "viewer",
    "ros2": "operator",
}


@dataclass(frozen=True)
class KeyRights:
    """Who may do what on ``key`` (a key expression over every robot)."""

    key: str
    write: tuple[str, ...] = ()
    serve: tuple[str, ...] = ()
    query: tuple[str, ...] = ()
    #: liveliness tokens on ``key``
    token: tuple[str, ...] = ()


def _row(key_of: Callable[[str], str], **rights: tuple[str, ...]) -> KeyRights:
    return KeyRights(_any_robot(key_of), **rights)


#: one row per key of design.md §3; issue 14 lists the owners
KEY_TABLE: tuple[KeyRights, ...] = (
    # state: written by its owner, queryable by everyone
    _row(keys.discovery_sequence, write=("discovery",), serve=("discovery",), query=EVERYONE),
    _row(keys.modules_all, token=("discovery",)),
    _row(keys.model_all, write=("modelgen",), serve=("modelgen",), query=EVERYONE),
    _row(keys.bus_joint_states, write=("actuator-bus",), serve=("actuator-bus",), query=EVERYONE),
    _row(keys.bus_status, write=("actuator-bus",), serve=("actuator-bus",), query=EVERYONE),
    _row(keys.bus_accepted, write=("actuator-bus",)),
    _row(keys.scene, write=("planner", "operator"), serve=("planner",), query=EVERYONE),
    # CAN frames: the drives (sim), the bus master and discovery's LSS master all send
    _row(keys.can, write=("sim", "actuator-bus", "discovery")),
    _row(keys.can_function, write=("sim", "actuator-bus", "discovery")),
    # commands: a put, or a query answered with an Ack by the key's owner (issue 21 item 4)
    _row(
        keys.bus_trajectory,
        write=("planner", "operator"),
        serve=("actuator-bus",),
        query=("planner", "operator"),
    ),
    _row(keys.planner_plan, serve=("planner",), query=("planner", "operator")),
    _row(keys.bus_stop, write=EVERYONE, serve=("actuator-bus",), query=EVERYONE),
    _row(keys.sim_plug, write=("operator",), serve=("sim",), query=("operator",)),
    _row(keys.sim_unplug, write=("operator",), serve=("sim",), query=("operator",)),
    # each service's state on the current model, put and served by the service itself
    *(
        _row(_status(service), write=(role,), serve=(role,), query=EVERYONE)
        for service, role in STATUS_ROLES.items()
    ),
    # each service's own liveliness token (Service(...) names; the bus is actuator_bus)
    _row(_token("discovery"), token=("discovery",)),
    _row(_token("modelgen"), token=("modelgen",)),
    _row(_token("planner"), token=("planner",)),
    _row(_token("actuator_bus"), token=("actuator-bus",)),
    _row(_token("sim"), token=("sim",)),
    _row(_token("recorder"), token=("recorder",)),
    _row(_token("viewer"), token=("viewer",)),
    _row(_token("replay"), token=("operator",)),
)

#: the robot ``moirs replay`` publishes under by default; the operator may write all of it
REPLAY_ROBOT = "replay"
#: the ROS 2 domain whose rmw_zenoh keys the ACL opens (rmw_zenoh's and ``moirs ros2``'s default)
ROS2_DOMAIN = 0
#: rmw_zenoh's data keys ``<domain>/<topic>/<type>/<hash>``, and below them the caches and
#: detection tokens of advanced publishers (transient local): ``@adv`` is a verbatim chunk,
#: which no wildcard matches, so it is named
ROS2_DATA = (f"{ROS2_DOMAIN}/**", f"{ROS2_DOMAIN}/**/@adv/**")
#: rmw_zenoh's graph: one liveliness token per node and per endpoint
ROS2_GRAPH = f"@ros2_lv/{ROS2_DOMAIN}/**"
_RECEIVE = (
    "put",
    "delete",
    "query",
    "reply",
    "declare_subscriber",
    "declare_queryable",
    "liveliness_token",
    "declare_liveliness_subscriber",
    "liveliness_query",
)


def rights_of(role: str) -> dict[str, list[str]]:
    """``right -> key expressions`` of ``role`` (rights: write, serve, query, token)."""
    out: dict[str, list[str]] = {"write": [], "serve": [], "query": [], "token": []}
    for row in KEY_TABLE:
        for right, holders in (
            ("write", row.write),
            ("serve", row.serve),
            ("query", row.query),
            ("token", row.token),
        ):
            if role in holders:
                out[right].append(row.key)
    if role == "operator":
        replay_all = keys.robot_all(REPLAY_ROBOT)
        for right in ("write", "token"):
            out[right].append(replay_all)
        out["write"] += ROS2_DATA
        out["serve"] += ROS2_DATA
    out["query"] += ROS2_DATA
    out["token"] += [*ROS2_DATA, ROS2_GRAPH]
    return out


_MESSAGES = {
    "write": ["put", "delete"],
    "serve": ["declare_queryable", "reply"],
    "query": ["query"],
    "token": ["liveliness_token"],
}


def acl_config() -> dict[str, Any]:
    """Zenoh's ``access_control`` section for a router in front of every moirs role."""
    everything = [keys.all_robots(), *ROS2_DATA, ROS2_GRAPH]
    rules: list[dict[str, Any]] = [
        # what every identity may ask for, and what the router may hand to it
        {
            "id": "read",
            "messages": ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"],
            "flows": ["ingress"],
            "permission": "allow",
            "key_exprs": everything,
        },
        {
            "id": "receive",
            "messages": list(_RECEIVE),
            "flows": ["egress"],
            "permission": "allow",
            "key_exprs": everything,
        },
    ]
    subjects = []
    policies = []
    for role in ROLES:
        subjects.append({"id": role, "cert_common_names": [role]})
        role_rules = ["read", "receive"]
        for right, key_exprs in rights_of(role).items():
            if not key_exprs:
                continue
            rule_id = f"{role}-{right}"
            rules.append(
                {
                    "id": rule_id,
                    "messages": _MESSAGES[right],
                    "flows": ["ingress"],
                    "permission": "allow",
                    "key_exprs": key_exprs,
                }
            )
            role_rules.append(rule_id)
        policies.append({"id": role, "rules": role_rules, "subjects": [role]})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


def acl_table_markdown() -> str:
    """The key table as docs/security.md shows it (a test keeps the two equal)."""

    def who(roles: tuple[str, ...]) -> str:
        return "everyone" if set(roles) == set(ROLES) and roles else ", ".join(roles) or "—"

    lines = [
        "| key (`moirs/*/...`) | put, delete | queryable, reply | query | liveliness token |",
        "|---|---|---|---|---|",
    ]
    for row in KEY_TABLE:
        suffix = row.key.split("/", 2)[2]
        cells = [who(row.write), who(row.serve), who(row.query), who(row.token)]
        lines.append(f"| `{suffix}` | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def zenohd_config(cert_dir: str = "/etc/moirs/certs", listen: str = "tls/0.0.0.0:7447") -> str:
    """A ``zenohd`` config (JSON5 text): mTLS only, certificates from ``cert_dir``, the ACL.

    deploy/zenohd-secure.json5 is this, for docker-compose and multi-machine set-ups
    (regenerate it with ``python -m common.fabric.acl > deploy/zenohd-secure.json5``).
    """
    import json

    tls = {
        "root_ca_certificate": f"{cert_dir}/ca.pem",
        "listen_certificate": f"{cert_dir}/router.pem",
        "listen_private_key": f"{cert_dir}/router.key",
        "enable_mtls": True,
    }
    config = {
        "mode": "router",
        "listen": {"endpoints": [listen]},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {"link": {"tls": tls}},
        "access_control": acl_config(),
    }
    header = (
        "// zenohd for moirs: mTLS only (certificates from `moirs certs`), and the ACL\n"
        "// generated from the key table in common/fabric/acl.py; do not edit by hand:\n"
        "// python -m common.fabric.acl > deploy/zenohd-secure.json5\n"
    )
    return header + json.dumps(config, indent=2) + "\n"


if __name__ == "__main__":
    print(zenohd_config(), end="")
