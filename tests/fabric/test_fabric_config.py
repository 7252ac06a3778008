"""Zenoh config from flags, ZENOH_CONFIG and files; key expressions and their validation."""

from __future__ import annotations

import argparse
from pathlib import Path

import pytest

from common.fabric import keys
from common.fabric.zenoh_conf import (
    DEFAULT_CONNECT,
    ZenohConfigError,
    add_zenoh_arguments,
    get_setting,
    make_config,
    zenoh_config_from_args,
)


def parse(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    add_zenoh_arguments(parser)
    return parser.parse_args(list(argv))


def test_defaults_are_client_to_loopback_without_multicast(monkeypatch) -> None:
    monkeypatch.delenv("ZENOH_CONFIG", raising=False)
    args = parse()
    assert args.robot == "arm"
    conf = zenoh_config_from_args(args)
    assert get_setting(conf, "mode") == "client"
    assert get_setting(conf, "connect/endpoints") == [DEFAULT_CONNECT]
    assert get_setting(conf, "scouting/multicast/enabled") is False


def test_flags_override(monkeypatch) -> None:
    monkeypatch.delenv("ZENOH_CONFIG", raising=False)
    args = parse(
        "--robot",
        "left",
        "--mode",
        "peer",
        "-e",
        "tcp/127.0.0.1:1",
        "-e",
        "tcp/127.0.0.1:2",
        "--listen",
        "tcp/127.0.0.1:3",
    )
    conf = zenoh_config_from_args(args)
    assert args.robot == "left"
    assert get_setting(conf, "mode") == "peer"
    assert get_setting(conf, "connect/endpoints") == ["tcp/127.0.0.1:1", "tcp/127.0.0.1:2"]
    assert get_setting(conf, "listen/endpoints") == ["tcp/127.0.0.1:3"]


def test_env_file_then_flags(monkeypatch, tmp_path: Path) -> None:
    file = tmp_path / "z.json5"
    file.write_text(
        '{ mode: "peer", connect: { endpoints: ["tcp/127.0.0.1:9"] },'
        " scouting: { multicast: { enabled: true } } }"
    )
    monkeypatch.setenv("ZENOH_CONFIG", str(file))
    conf = zenoh_config_from_args(parse())
    assert get_setting(conf, "mode") == "peer"
    assert get_setting(conf, "connect/endpoints") == ["tcp/127.0.0.1:9"]
    assert get_setting(conf, "scouting/multicast/enabled") is True, "the user's file turns it on"
    conf = zenoh_config_from_args(parse("--mode", "client", "--connect", "tcp/127.0.0.1:5"))
    assert get_setting(conf, "mode") == "client"
    assert get_setting(conf, "connect/endpoints") == ["tcp/127.0.0.1:5"]


def test_config_flag_wins_over_env_and_keeps_multicast_off(monkeypatch, tmp_path: Path) -> None:
    env_file, flag_file = tmp_path / "env.json5", tmp_path / "flag.json5"
    env_file.write_text('{ mode: "peer" }')
    flag_file.write_text('{ mode: "router", listen: { endpoints: ["tcp/127.0.0.1:0"] } }')
    monkeypatch.setenv("ZENOH_CONFIG", str(env_file))
    conf = zenoh_config_from_args(parse("--config", str(flag_file)))
    assert get_setting(conf, "mode") == "router"
    assert get_setting(conf, "connect/endpoints") in (None, []), (
        "a router does not connect to itself"
    )
    assert get_setting(conf, "scouting/multicast/enabled") is False


def test_bad_config_file_names_it(tmp_path: Path) -> None:
    with pytest.raises(ZenohConfigError, match=r"nope\.json5"):
        make_config(config_file=tmp_path / "nope.json5")
    bad = tmp_path / "bad.json5"
    bad.write_text("{ mode: ")
    with pytest.raises(ZenohConfigError, match=r"bad\.json5.*invalid"):
        make_config(config_file=bad)
    with pytest.raises(ZenohConfigError, match="'satellite'"):
        make_config(mode="satellite")


def test_bad_robot_flag_exits_2(capsys) -> None:
    with pytest.raises(SystemExit) as exit_info:
        parse("--robot", "a/b")
    assert exit_info.value.code == 2
    assert "'a/b'" in capsys.readouterr().err


def test_every_key_of_design_section_3() -> None:
    assert keys.prefix("arm") == "moirs/arm"
    assert keys.discovery_sequence("r2") == "moirs/r2/discovery/sequence"
    assert keys.model_urdf() == "moirs/arm/model/urdf"
    assert keys.model_srdf() == "moirs/arm/model/srdf"
    assert keys.model_info() == "moirs/arm/model/info"
    assert keys.scene() == "moirs/arm/scene"
    assert keys.planner_plan() == "moirs/arm/planner/plan"
    assert keys.bus_trajectory() == "moirs/arm/bus/trajectory"
    assert keys.bus_stop() == "moirs/arm/bus/stop"
    assert keys.bus_joint_states() == "moirs/arm/bus/joint_states"
    assert keys.bus_status() == "moirs/arm/bus/status"
    assert keys.sim_plug() == "moirs/arm/sim/plug"
    assert keys.sim_unplug() == "moirs/arm/sim/unplug"
    assert keys.alive("arm", "planner") == "moirs/arm/alive/planner"
    assert keys.module_token("arm", 3) == "moirs/arm/modules/3"
    assert keys.can("arm") == "moirs/arm/can"
    assert keys.split("moirs/arm/bus/status") == ("arm", "bus/status")
    assert keys.split("other/arm/x") is None


@pytest.mark.parametrize("bad", ["", "a/b", "a*", "$x", "a#", "a?b", " arm", "my arm"])
def test_bad_robot_names_are_named_in_the_error(bad: str) -> None:
    with pytest.raises(ValueError) as info:
        keys.prefix(bad)
    assert "robot name" in str(info.value)
    if bad:
        assert repr(bad) in str(info.value)


def test_bad_service_and_position() -> None:
    with pytest.raises(ValueError, match="service name 'a/b'"):
        keys.alive("arm", "a/b")
    with pytest.raises(ValueError, match="got 0"):
        keys.module_token("arm", 0)
