"""docker-compose.yml parses, and every container's command exists and answers --help.

No Docker engine runs on our machines, so the containers' commands are run here directly.
The compose file is secure by default (issue 14): a one-shot ``certs`` container, zenohd
with the shipped mTLS + ACL config, and each service with its own role's client config.
"""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from tests.conftest import run_moirs

ROOT = Path(__file__).resolve().parents[2]
COMPOSE = yaml.safe_load((ROOT / "docker-compose.yml").read_text())
MOIRS_SERVICES = {
    name: svc for name, svc in COMPOSE["services"].items() if name not in ("zenohd", "certs")
}
#: the certificate each container uses, where it is not the container's name
ROLE_OF = {"record": "recorder"}


def test_compose_has_a_router_and_one_container_per_service() -> None:
    assert COMPOSE["services"]["zenohd"]["image"].startswith("eclipse/zenoh")
    assert set(MOIRS_SERVICES) >= {
        "sim",
        "discovery",
        "modelgen",
        "planner",
        "actuator-bus",
        "record",
    }
    for name, svc in MOIRS_SERVICES.items():
        assert svc["image"] == "moirs:latest", name
        assert svc["build"] == ".", name
        role = ROLE_OF.get(name, name)
        assert svc["environment"]["ZENOH_CONFIG"] == f"/etc/moirs/certs/{role}.json5", name
        assert "./certs:/etc/moirs/certs:ro" in svc["volumes"], name
        assert svc["depends_on"]["certs"]["condition"] == "service_completed_successfully"
    assert (ROOT / "Dockerfile").read_text().count("FROM ") == 1


def test_compose_is_secure_by_default(tmp_path) -> None:  # type: ignore[no-untyped-def]
    import json

    import zenoh

    from common.fabric.certs import ROLES, CertDir

    zenohd = COMPOSE["services"]["zenohd"]
    assert zenohd["command"] == ["--config", "/etc/moirs/zenohd-secure.json5"]
    assert "./deploy/zenohd-secure.json5:/etc/moirs/zenohd-secure.json5:ro" in zenohd["volumes"]
    conf = zenoh.Config.from_file(str(ROOT / "deploy" / "zenohd-secure.json5"))
    assert json.loads(conf.get_json("listen/endpoints")) == ["tls/0.0.0.0:7447"]
    assert json.loads(conf.get_json("access_control/enabled")) is True
    # the certs container's command, twice: the second run keeps the first run's CA
    command = COMPOSE["services"]["certs"]["command"]
    assert command[0] == "certs" and command[1] == "/etc/moirs/certs"
    args = [str(tmp_path / "certs"), *command[2:]]
    assert run_moirs(*command[:1], *args).returncode == 0
    ca = CertDir(tmp_path / "certs").ca.read_bytes()
    out = run_moirs(*command[:1], *args)
    assert out.returncode == 0 and "keeping" in out.stdout, out.stderr
    assert CertDir(tmp_path / "certs").ca.read_bytes() == ca
    for name in MOIRS_SERVICES:
        role = ROLE_OF.get(name, name)
        assert role in ROLES, name
        client = zenoh.Config.from_file(str(CertDir(tmp_path / "certs").client_config(role)))
        assert json.loads(client.get_json("connect/endpoints")) == ["tls/zenohd:7447"]


def test_a_restarted_recorder_container_keeps_every_file() -> None:
    record = COMPOSE["services"]["record"]
    assert record["restart"] == "unless-stopped"
    assert record["command"][:3] == ["record", "-o", "/data/moirs.mcap"]
    help_text = run_moirs("record", "--help").stdout
    assert "never" in help_text and "overwritten" in help_text


def test_client_config_in_the_image_loads_and_connects_to_zenohd() -> None:
    import zenoh

    conf = zenoh.Config.from_file(str(ROOT / "deploy" / "zenoh-client.json5"))
    assert '"tcp/zenohd:7447"' in conf.get_json("connect/endpoints")
    assert conf.get_json("scouting/multicast/enabled") == "false"


@pytest.mark.parametrize("name", sorted(MOIRS_SERVICES))
def test_each_container_command_answers_help(name: str) -> None:
    command = MOIRS_SERVICES[name]["command"][0]
    out = run_moirs(command, "--help")
    assert out.returncode == 0, out.stderr
    assert "--connect" in out.stdout and "--robot" in out.stdout
