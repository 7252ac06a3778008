"""``moirs certs DIR``: a certificate authority and one mTLS certificate per role.

Every moirs process in secure mode (``moirs up --secure DIR``, docker-compose) proves who it
is with a certificate whose common name is its role; the router's ACL
(:mod:`common.fabric.acl`) grants each role its keys. The directory holds:

- ``ca.pem`` (the CA certificate every party trusts) and ``ca.key`` (kept to issue more);
- ``ROLE.pem`` / ``ROLE.key`` for each of :data:`ROLES`, and ``router.pem`` / ``router.key``,
  the router's server certificate, valid for ``localhost``, ``127.0.0.1``, ``zenohd`` and
  any ``--host`` given;
- ``ROLE.json5``: a complete Zenoh client config for that role (mTLS, the certificates
  inlined as base64, so that the file works wherever it is mounted), for ``--config``;
- ``router.json5``: a complete router config: mTLS only, listening on ``tls/...``, with the
  generated ACL.

Keys are ECDSA P-256, written owner-readable only (0600).
"""

from __future__ import annotations

import base64
import datetime
import ipaddress
import json
import os
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from common.fabric.exceptions import MoirsError

__all__ = [
    "DEFAULT_HOSTS",
    "ROLES",
    "ROUTER",
    "CertDir",
    "CertError",
    "client_settings",
    "make_certs",
    "router_settings",
    "tls_endpoint",
]

#: every identity of the system; a certificate's common name is its role
ROLES = (
    "discovery",
    "modelgen",
    "planner",
    "actuator-bus",
    "sim",
    "recorder",
    "operator",
    "viewer",
)
ROUTER = "router"
#: names the router certificate is valid for: one machine, and the compose file's router
DEFAULT_HOSTS = ("localhost", "127.0.0.1", "zenohd")
DEFAULT_ENDPOINT = "tls/127.0.0.1:7447"
_TLS = "transport/link/tls"
#: one certificate per identity serves as a client and, for the router, as a server
_BOTH_WAYS = x509.ExtendedKeyUsage(
    [ExtendedKeyUsageOID.CLIENT_AUTH, ExtendedKeyUsageOID.SERVER_AUTH]
)


class CertError(MoirsError, ValueError):
    """A certificate directory is missing, incomplete, or would be overwritten."""


@dataclass(frozen=True)
class CertDir:
    """The files of a certificate directory made by :func:`make_certs`."""

    path: Path

    def __post_init__(self) -> None:
        object.__setattr__(self, "path", Path(self.path))  # a str is welcome too

    @property
    def ca(self) -> Path:
        return self.path / "ca.pem"

    def cert(self, role: str) -> Path:
        return self.path / f"{_known(role)}.pem"

    def key(self, role: str) -> Path:
        return self.path / f"{_known(role)}.key"

    def client_config(self, role: str) -> Path:
        """``ROLE.json5``: the Zenoh client config of ``role``."""
        if role == ROUTER:
            raise CertError("the router has router.json5, not a client config")
        return self.path / f"{_known(role)}.json5"

    @property
    def router_config(self) -> Path:
        return self.path / "router.json5"

    def check(self) -> CertDir:
        """Self, if every file exists; else a :class:`CertError` naming what is missing."""
        wanted = [self.ca, self.cert(ROUTER), self.key(ROUTER)]
        wanted += [p for role in ROLES for p in (self.cert(role), self.key(role))]
        missing = [p.name for p in wanted if not p.is_file()]
        if missing:
            raise CertError(
                f"certificate directory {str(self.path)!r} lacks {', '.join(missing)}; "
                f"make it with `moirs certs {self.path}`"
            )
        return self


def _known(role: str) -> str:
    if role != ROUTER and role not in ROLES:
        raise CertError(f"unknown role {role!r}: expected one of {', '.join(ROLES)} or router")
    return role


def _name(common_name: str) -> x509.Name:
    return x509.Name(
        [
            x509.NameAttribute(NameOID.ORGANIZATION_NAME, "moirs"),
            x509.NameAttribute(NameOID.COMMON_NAME, common_name),
        ]
    )


def _san(hosts: Iterable[str]) -> x509.SubjectAlternativeName:
    names: list[x509.GeneralName] = []
    for host in hosts:
        try:
            names.append(x509.IPAddress(ipaddress.ip_address(host)))
        except ValueError:
            names.append(x509.DNSName(host))
    return x509.SubjectAlternativeName(names)


def _pem_key(key: ec.EllipticCurvePrivateKey) -> bytes:
    return key.private_bytes(
        serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
    )


def _write(path: Path, data: bytes, secret: bool = False) -> None:
    path.write_bytes(data)
    if secret:
        os.chmod(path, 0o600)


def _issue(
    common_name: str,
    ca_key: ec.EllipticCurvePrivateKey,
    ca_cert: x509.Certificate | None,
    days: int,
    hosts: Iterable[str] = (),
) -> tuple[x509.Certificate, ec.EllipticCurvePrivateKey]:
    key = ec.generate_private_key(ec.SECP256R1()) if ca_cert is not None else ca_key
    now = datetime.datetime.now(datetime.UTC)
    is_ca = ca_cert is None
    builder = (
        x509.CertificateBuilder()
        .subject_name(_name(common_name))
        .issuer_name(_name(common_name) if is_ca else ca_cert.subject)  # type: ignore[union-attr]
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))  # clock skew between machines
        .not_valid_after(now + datetime.timedelta(days=days))
        .add_extension(x509.BasicConstraints(ca=is_ca, path_length=0 if is_ca else None), True)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), False)
        .add_extension(
            x509.KeyUsage(
                digital_signature=True,
                key_cert_sign=is_ca,
                crl_sign=is_ca,
                content_commitment=False,
                key_encipherment=False,
                data_encipherment=False,
                key_agreement=not is_ca,
                encipher_only=False,
                decipher_only=False,
            ),
            True,
        )
    )
    if not is_ca:
        builder = builder.add_extension(
            x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), False
        ).add_extension(
            x509.ExtendedKeyUsage(
                [ExtendedKeyUsageOID.CLIENT_AUTH, ExtendedKeyUsageOID.SERVER_AUTH]
            ),
            False,
        )
        builder = builder.add_extension(_san([common_name, *hosts]), False)
    return builder.sign(ca_key, hashes.SHA256()), key


def _b64(path: Path) -> str:
    return base64.b64encode(path.read_bytes()).decode("ascii")


def client_settings(certs: CertDir, role: str) -> dict[str, Any]:
    """Zenoh settings (``key -> value``) for a client with ``role``'s certificate."""
    return {
        f"{_TLS}/root_ca_certificate_base64": _b64(certs.ca),
        f"{_TLS}/connect_certificate_base64": _b64(certs.cert(role)),
        f"{_TLS}/connect_private_key_base64": _b64(certs.key(role)),
        f"{_TLS}/enable_mtls": True,
    }


def router_settings(certs: CertDir, acl: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """Zenoh settings for the mTLS router, with ``acl`` as its ``access_control``."""
    settings: dict[str, Any] = {
        f"{_TLS}/root_ca_certificate_base64": _b64(certs.ca),
        f"{_TLS}/listen_certificate_base64": _b64(certs.cert(ROUTER)),
        f"{_TLS}/listen_private_key_base64": _b64(certs.key(ROUTER)),
        f"{_TLS}/enable_mtls": True,
    }
    if acl is not None:
        settings["access_control"] = dict(acl)
    return settings


def tls_endpoint(endpoint: str) -> str:
    """``endpoint`` on TLS: ``tcp/H:P`` becomes ``tls/H:P``; ``tls/...`` stays."""
    scheme, sep, rest = endpoint.partition("/")
    if not sep or scheme not in ("tcp", "tls") or not rest:
        raise CertError(f"endpoint {endpoint!r}: expected tls/HOST:PORT (or tcp/HOST:PORT)")
    return f"tls/{rest}"


def _nest(settings: Mapping[str, Any]) -> dict[str, Any]:
    tree: dict[str, Any] = {}
    for key, value in settings.items():
        node = tree
        *path, leaf = key.split("/")
        for part in path:
            node = node.setdefault(part, {})
        node[leaf] = value
    return tree


def _config_text(settings: Mapping[str, Any], comment: str) -> str:
    return f"// {comment}\n" + json.dumps(_nest(settings), indent=2) + "\n"


def make_certs(
    directory: str | Path,
    *,
    hosts: Iterable[str] = (),
    connect: str = DEFAULT_ENDPOINT,
    listen: str = DEFAULT_ENDPOINT,
    days: int = 365,
    force: bool = False,
) -> CertDir:
    """Write a CA, every role's certificate and the configs into ``directory``.

    An existing CA is not replaced unless ``force``: certificates already handed out would
    stop working. ``connect`` goes into the client configs, ``listen`` into router.json5.
    """
    from common.fabric.acl import acl_config

    certs = CertDir(Path(directory))
    if certs.ca.exists() and not force:
        raise CertError(f"{str(certs.ca)!r} exists; pass --force to replace every certificate")
    if days < 1:
        raise CertError(f"certificate lifetime must be >= 1 day, got {days}")
    connect, listen = tls_endpoint(connect), tls_endpoint(listen)
    certs.path.mkdir(parents=True, exist_ok=True)
    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_cert, _ = _issue("moirs-ca", ca_key, None, days)
    _write(certs.ca, ca_cert.public_bytes(serialization.Encoding.PEM))
    _write(certs.path / "ca.key", _pem_key(ca_key), secret=True)
    for role in (ROUTER, *ROLES):
        extra = (*DEFAULT_HOSTS, *hosts) if role == ROUTER else ()
        cert, key = _issue(role, ca_key, ca_cert, days, extra)
        _write(certs.cert(role), cert.public_bytes(serialization.Encoding.PEM))
        _write(certs.key(role), _pem_key(key), secret=True)
    base = {"scouting/multicast/enabled": False}
    for role in ROLES:
        settings = {"mode": "client", "connect/endpoints": [connect], **base}
        settings |= client_settings(certs, role)
        text = _config_text(settings, f"moirs {role}: Zenoh client with mTLS (moirs certs)")
        _write(certs.client_config(role), text.encode(), secret=True)
    settings = {"mode": "router", "listen/endpoints": [listen], "connect/endpoints": [], **base}
    settings |= router_settings(certs, acl_config())
    text = _config_text(settings, "moirs router: mTLS only, with the generated ACL (moirs certs)")
    _write(certs.router_config, text.encode(), secret=True)
    return certs.check()
