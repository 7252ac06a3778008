"""docker-compose.yml parses, and every container's command exists and answers --help.

No Docker engine runs on our machines, so the containers' commands are run here directly.
"""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from tests.conftest import run_moirs

ROOT = Path(__file__).resolve().parents[1]
COMPOSE = yaml.safe_load((ROOT / "docker-compose.yml").read_text())
MOIRS_SERVICES = {name: svc for name, svc in COMPOSE["services"].items() if name != "zenohd"}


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
        assert svc["environment"]["ZENOH_CONFIG"] == "/etc/moirs/zenoh-client.json5"
    assert (ROOT / "Dockerfile").read_text().count("FROM ") == 1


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
