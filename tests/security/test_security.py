"""mTLS and the ACL on a real in-process Zenoh router (issue 14, item 3).

The expectations below are written out from issue 14's list of owners, not read back from
:mod:`common.fabric.acl`, so a wrong table fails here.
"""

from __future__ import annotations

import json
import stat
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
import zenoh
from cryptography import x509
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.hazmat.primitives.serialization import load_pem_private_key

from common.fabric import keys
from common.fabric.acl import acl_config
from common.fabric.certs import ROLES, ROUTER, CertDir, CertError, client_settings, make_certs
from common.fabric.zenoh_conf import Router, apply_settings, start_router
from tests.conftest import run_moirs, wait_for

ROOT = Path(__file__).resolve().parents[2]
EVERYONE = set(ROLES)
#: issue 14: key -> the roles whose puts get through (discovery also sends CAN: LSS master)
WRITERS: dict[str, set[str]] = {
    keys.discovery_sequence(): {"discovery"},
    keys.model_info(): {"modelgen"},
    keys.model_urdf(): {"modelgen"},
    keys.bus_joint_states(): {"actuator-bus"},
    keys.bus_status(): {"actuator-bus"},
    keys.can(): {"sim", "actuator-bus", "discovery"},
    keys.bus_trajectory(): {"planner", "operator"},
    keys.scene(): {"planner", "operator"},
    keys.sim_plug(): {"operator"},
    keys.sim_unplug(): {"operator"},
    keys.bus_stop(): EVERYONE,
    "moirs/arm/custom/raw": set(),  # not in the table: nobody
}


@pytest.fixture(scope="module")
def certs(tmp_path_factory: pytest.TempPathFactory) -> CertDir:
    return make_certs(tmp_path_factory.mktemp("certs"))


@pytest.fixture(scope="module")
def secure_router(certs: CertDir) -> Iterator[Router]:
    from common.fabric.certs import router_settings

    with start_router(scheme="tls", settings=router_settings(certs, acl_config())) as router:
        yield router


@pytest.fixture
def client(secure_router: Router, certs: CertDir) -> Iterator[Callable[[str], zenoh.Session]]:
    sessions: list[zenoh.Session] = []

    def open_as(role: str) -> zenoh.Session:
        conf = apply_settings(secure_router.client_config(), client_settings(certs, role))
        session = zenoh.open(conf)
        sessions.append(session)
        return session

    yield open_as
    for session in sessions:
        session.close()


class Inbox:
    """Every (key, payload) a subscriber got, thread-safe."""

    def __init__(self, session: zenoh.Session, key_expr: str = keys.robot_all()) -> None:
        self.items: list[tuple[str, bytes]] = []
        self._lock = threading.Lock()
        self.sub = session.declare_subscriber(key_expr, self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        with self._lock:
            self.items.append((str(sample.key_expr), bytes(sample.payload.to_bytes())))

    def payloads(self) -> set[bytes]:
        with self._lock:
            return {p for _k, p in self.items}


def test_certs_make_a_ca_and_one_certificate_per_role(certs: CertDir) -> None:
    ca = x509.load_pem_x509_certificate(certs.ca.read_bytes())
    assert ca.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    for role in (*ROLES, ROUTER):
        cert = x509.load_pem_x509_certificate(certs.cert(role).read_bytes())
        cn = cert.subject.get_attributes_for_oid(x509.NameOID.COMMON_NAME)[0].value
        assert cn == role
        assert cert.issuer == ca.subject
        cert.verify_directly_issued_by(ca)  # raises on a bad signature
        assert not cert.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
        assert stat.S_IMODE(certs.key(role).stat().st_mode) == 0o600, role
        key = load_pem_private_key(certs.key(role).read_bytes(), None)
        assert isinstance(key, ec.EllipticCurvePrivateKey)
        assert key.public_key() == cert.public_key(), f"{role}: key and certificate differ"
    router = x509.load_pem_x509_certificate(certs.cert(ROUTER).read_bytes())
    names = router.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert {"localhost", "zenohd"} <= set(names.get_values_for_type(x509.DNSName))
    assert "127.0.0.1" in {str(ip) for ip in names.get_values_for_type(x509.IPAddress)}
    for role in ROLES:  # every client config loads in Zenoh as it is
        conf = zenoh.Config.from_file(str(certs.client_config(role)))
        assert json.loads(conf.get_json("transport/link/tls/enable_mtls")) is True
    router_conf = zenoh.Config.from_file(str(certs.router_config))
    assert json.loads(router_conf.get_json("access_control/enabled")) is True


def test_certs_never_replace_a_ca_unasked(certs: CertDir, tmp_path: Path) -> None:
    with pytest.raises(CertError, match="exists; pass --force"):
        make_certs(certs.path)
    out = run_moirs("certs", str(certs.path))
    assert out.returncode == 2 and "--force" in out.stderr, out.stderr
    before = certs.ca.read_bytes()
    assert run_moirs("certs", str(certs.path), "--exist-ok").returncode == 0
    assert certs.ca.read_bytes() == before
    fresh = tmp_path / "fresh"
    out = run_moirs("certs", str(fresh), "--host", "robot.local", "--connect", "tls/zenohd:7447")
    assert out.returncode == 0, out.stderr
    conf = zenoh.Config.from_file(str(CertDir(fresh).client_config("sim")))
    assert json.loads(conf.get_json("connect/endpoints")) == ["tls/zenohd:7447"]
    router = x509.load_pem_x509_certificate(CertDir(fresh).cert(ROUTER).read_bytes())
    sans = router.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert "robot.local" in sans.get_values_for_type(x509.DNSName)
    with pytest.raises(CertError, match="unknown role 'admin'"):
        CertDir(fresh).cert("admin")


def test_shipped_zenohd_config_carries_the_generated_acl() -> None:
    text = (ROOT / "deploy" / "zenohd-secure.json5").read_text()
    shipped = json.loads("\n".join(x for x in text.splitlines() if not x.startswith("//")))
    assert shipped["access_control"] == acl_config(), "regenerate: python -m common.fabric.acl"
    tls = shipped["transport"]["link"]["tls"]
    assert tls["enable_mtls"] is True
    assert shipped["listen"]["endpoints"] == ["tls/0.0.0.0:7447"]
    conf = zenoh.Config.from_file(str(ROOT / "deploy" / "zenohd-secure.json5"))
    assert json.loads(conf.get_json("access_control/default_permission")) == "deny"


def test_without_a_certificate_a_client_cannot_connect(
    secure_router: Router, certs: CertDir, tmp_path: Path
) -> None:
    plain_tcp = zenoh.Config()
    apply_settings(plain_tcp, {"mode": "client", "scouting/multicast/enabled": False})
    apply_settings(plain_tcp, {"connect/endpoints": [secure_router.endpoint.replace("tls", "tcp")]})
    no_cert = secure_router.client_config()
    ca_only = {k: v for k, v in client_settings(certs, "operator").items() if "connect_" not in k}
    apply_settings(no_cert, ca_only)
    stranger = make_certs(tmp_path / "other-ca")  # a well-formed certificate, wrong CA
    foreign = apply_settings(secure_router.client_config(), client_settings(certs, "operator"))
    apply_settings(foreign, {k: v for k, v in client_settings(stranger, "operator").items()})
    for what, conf in (
        ("plain tcp", plain_tcp),
        ("no certificate", no_cert),
        ("other CA", foreign),
    ):
        with pytest.raises(zenoh.ZError):
            session = zenoh.open(conf)
            session.close()
            pytest.fail(f"{what}: connected")


def test_each_role_gets_through_only_on_its_own_keys(client) -> None:  # type: ignore[no-untyped-def]
    inbox = Inbox(client("recorder"))
    sessions = {role: client(role) for role in ROLES}
    probe = sessions["operator"].declare_publisher(keys.bus_stop())
    wait_for(lambda: probe.matching_status.matching, what="the recorder's subscriber")
    sent = {}
    for role, session in sessions.items():
        for key in WRITERS:
            payload = f"{role}|{key}".encode()
            sent[payload] = role in WRITERS[key]
            session.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)
    allowed = {p for p, ok in sent.items() if ok}
    wait_for(lambda: allowed <= inbox.payloads(), timeout_s=10, what="every allowed put")
    time.sleep(0.3)  # a denied put that slipped through would have arrived by now
    got = inbox.payloads() & set(sent)
    assert got == allowed, {
        "dropped but allowed": sorted(allowed - got),
        "delivered but denied": sorted(got - allowed),
    }
    assert len(allowed) == sum(len(w) for w in WRITERS.values()) == 22


def test_only_owners_serve_and_only_planner_or_operator_ask_for_plans(client) -> None:  # type: ignore[no-untyped-def]
    modelgen, viewer, operator = client("modelgen"), client("viewer"), client("operator")
    modelgen.declare_queryable(keys.model_all(), lambda q: q.reply(keys.model_info(), b"real"))
    viewer.declare_queryable(keys.discovery_sequence(), lambda q: q.reply(q.key_expr, b"spoof"))
    client("planner").declare_queryable(
        keys.planner_plan(), lambda q: q.reply(keys.planner_plan(), b"plan")
    )

    def answers(session: zenoh.Session, key: str) -> list[bytes]:
        return [bytes(r.ok.payload.to_bytes()) for r in session.get(key, timeout=1.5) if r.ok]

    wait_for(lambda: answers(viewer, keys.model_info()) == [b"real"], what="modelgen's answer")
    assert answers(operator, keys.discovery_sequence()) == [], "a viewer may not serve"
    assert answers(operator, keys.planner_plan()) == [b"plan"]
    assert answers(viewer, keys.planner_plan()) == [], "a viewer may not ask for plans"
    assert answers(client("recorder"), keys.planner_plan()) == []


def test_a_liveliness_token_counts_only_from_its_owner(client) -> None:  # type: ignore[no-untyped-def]
    operator = client("operator")
    fake = client("viewer").liveliness().declare_token(keys.alive("arm", "actuator_bus"))
    real = client("sim").liveliness().declare_token(keys.alive("arm", "sim"))

    def alive() -> set[str]:
        replies = operator.liveliness().get(keys.alive_all(), timeout=1.0)
        return {str(r.ok.key_expr) for r in replies if r.ok}

    wait_for(lambda: keys.alive("arm", "sim") in alive(), what="the sim's token")
    assert keys.alive("arm", "actuator_bus") not in alive(), "a viewer posed as the bus"
    fake.undeclare()
    real.undeclare()


def test_docs_show_the_key_table_the_acl_is_made_from() -> None:
    from common.fabric.acl import acl_table_markdown

    text = (ROOT / "docs" / "security.md").read_text()
    start = text.index("<!-- acl-table")
    table = text[text.index("\n", start) + 1 : text.index("<!-- /acl-table -->")]
    assert table == acl_table_markdown(), "docs/security.md's table is stale"


def test_moirs_up_secure_needs_a_certificate_directory(tmp_path: Path) -> None:
    out = run_moirs("up", "--secure", str(tmp_path / "none"), "--log-dir", str(tmp_path))
    assert out.returncode == 2
    assert "lacks ca.pem" in out.stderr and "moirs certs" in out.stderr, out.stderr


ROS2_STATES = "0/joint_states/sensor_msgs::msg::dds_::JointState_/RIHS01_test"
ROS2_DESCRIPTION = "0/robot_description/std_msgs::msg::dds_::String_/RIHS01_test"
ROS2_TRAJECTORY = "0/moirs/joint_trajectory/trajectory_msgs::msg::dds_::JointTrajectory_/RIHS01_t"


def test_ros2_domain_0_is_read_by_everyone_and_written_by_the_operator(  # type: ignore[no-untyped-def]
    client, secure_router: Router, certs: CertDir
) -> None:
    """``moirs up --secure --ros2``: the bridge (operator) publishes, any ROS 2 node reads
    and shows up in the graph; only the operator may publish a trajectory."""
    operator, viewer = client("operator"), client("viewer")
    seen_by_viewer, seen_by_operator = Inbox(viewer, "0/**"), Inbox(operator, "0/**")
    probe = operator.declare_publisher(ROS2_STATES)

    def streamed() -> bool:
        # a state is streamed, as the bridge's joint states are: the matching status also
        # counts the operator's own subscriber, so one put could beat the viewer's
        # declaration to the router
        probe.put(b"operator-state")
        return b"operator-state" in seen_by_viewer.payloads()

    wait_for(streamed, timeout_s=10.0, what="the bridge's state", poll_s=0.05)
    viewer.put(ROS2_TRAJECTORY, b"viewer-trajectory")
    viewer.put(ROS2_STATES, b"viewer-state")
    operator.put(ROS2_TRAJECTORY, b"operator-trajectory")
    wait_for(lambda: b"operator-trajectory" in seen_by_operator.payloads(), what="a trajectory")
    time.sleep(0.3)
    assert not {b"viewer-trajectory", b"viewer-state"} & seen_by_operator.payloads()

    # transient local (/robot_description): a late joiner gets the operator's cached sample
    # (an advanced publisher, as the bridge's: its session stamps samples)
    conf = apply_settings(secure_router.client_config(), client_settings(certs, "operator"))
    conf.insert_json5("timestamping/enabled", "true")
    with zenoh.open(conf) as stamped:
        cached = zenoh.ext.declare_advanced_publisher(
            stamped, ROS2_DESCRIPTION, cache=zenoh.ext.CacheConfig(1), publisher_detection=True
        )
        cached.put(b"<robot/>")
        late: list[bytes] = []
        zenoh.ext.declare_advanced_subscriber(
            viewer,
            ROS2_DESCRIPTION,
            lambda s: late.append(bytes(s.payload.to_bytes())),
            history=zenoh.ext.HistoryConfig(detect_late_publishers=True),
        )
        wait_for(lambda: late == [b"<robot/>"], what="the late joiner's history")

    # the ROS 2 graph: a viewer's node is listed; nothing in moirs/** opened by these rows
    node = "@ros2_lv/0/1234/0/0/NN/%/%/rviz"
    token = viewer.liveliness().declare_token(node)
    wait_for(
        lambda: (
            node in {str(r.ok.key_expr) for r in operator.liveliness().get("@ros2_lv/0/**") if r.ok}
        ),
        what="the viewer's node in the graph",
    )
    token.undeclare()
