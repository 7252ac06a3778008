"""The limits and controller YAML file."""

from __future__ import annotations

import math

import pytest
import yaml

from common.model.catalogue import default_catalogue
from common.model.kinematics import build_model
from common.model.limits import (
    ACCELERATION_TIME_S,
    JERK_TIME_S,
    LimitsError,
    arm_limits,
    limits_from_yaml,
    limits_to_yaml,
)
from common.model.sequence import parse_sequence


def test_per_joint_limits_defaults_and_round_trip() -> None:
    kin = build_model(parse_sequence("H1-H4(pivot=90)-L4"))
    limits = arm_limits(kin)
    cat = default_catalogue()
    assert [j.node_id for j in limits.joints] == [1, 2, 3]
    for joint, kind in zip(limits.joints, "HHL", strict=True):
        act = cat.actuators[kind]
        v = act.rated_speed_rpm * 2 * math.pi / 60
        assert joint.kind == kind and joint.velocity_rad_s == pytest.approx(v)
        assert joint.acceleration_rad_s2 == pytest.approx(v / ACCELERATION_TIME_S)
        assert joint.jerk_rad_s3 == pytest.approx(v / ACCELERATION_TIME_S / JERK_TIME_S)
        assert joint.upper_rad == pytest.approx(math.radians(170)) == -joint.lower_rad
        assert joint.pid == (2.0, 0.0, 0.05)
        assert (joint.nominal_torque_nm, joint.peak_torque_nm) == (
            act.nominal_torque_nm,
            act.peak_torque_nm,
        )
    text = limits_to_yaml(limits)
    assert yaml.safe_load(text)["joints"][2]["pid"] == {"p": 2.0, "i": 0.0, "d": 0.05}
    assert limits_from_yaml(text) == limits


def test_custom_ramp_times() -> None:
    limits = arm_limits(
        build_model(parse_sequence("H3-L4")), acceleration_time_s=1.0, jerk_time_s=0.5
    )
    j = limits.joints[0]
    assert j.acceleration_rad_s2 == pytest.approx(j.velocity_rad_s)
    assert j.jerk_rad_s3 == pytest.approx(2 * j.velocity_rad_s)
    with pytest.raises(LimitsError, match="jerk_time_s=0"):
        arm_limits(build_model(parse_sequence("H3-L4")), jerk_time_s=0)


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda d: d.pop("schema"), "missing 'schema'"),
        (lambda d: d["joints"][0].update(node_id=0), "node_id = 0"),
        (
            lambda d: d["joints"][1]["position_rad"].update(upper="x"),
            r"joints\[1\].position_rad.upper = 'x'",
        ),
        (lambda d: d["joints"][0].pop("pid"), r"joints\[0\]: missing 'pid'"),
    ],
)
def test_malformed_limits_files_name_the_bad_entry(edit, message: str) -> None:
    doc = yaml.safe_load(limits_to_yaml(arm_limits(build_model(parse_sequence("H3-L4")))))
    edit(doc)
    with pytest.raises(LimitsError, match=message):
        limits_from_yaml(yaml.safe_dump(doc))
