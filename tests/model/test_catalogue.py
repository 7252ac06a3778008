"""The module catalogue: data-driven parts with computed inertials."""

from __future__ import annotations

import re

import numpy as np
import pytest

from common.fabric.exceptions import CatalogueError
from common.model.catalogue import default_catalogue, load_catalogue
from common.model.sequence import parse_sequence
from common.model.urdf import sequence_to_urdf


def test_table1_numbers_come_from_the_paper() -> None:
    cat = default_catalogue()
    h, low = cat.actuators["H"], cat.actuators["L"]
    assert (h.rated_speed_rpm, h.nominal_torque_nm, h.peak_torque_nm, h.epsilon) == (
        12.2,
        12,
        30.5,
        3,
    )
    assert (low.rated_speed_rpm, low.nominal_torque_nm, low.peak_torque_nm, low.epsilon) == (
        20.3,
        3.6,
        6.8,
        3,
    )
    assert cat.part(h.actuator).mass_kg == 0.57 and cat.part(h.actuator).mass_source == "paper"
    assert cat.part(low.actuator).mass_kg == 0.357
    assert h.pid == (2.0, 0.0, 0.05)


def test_estimated_numbers_are_marked() -> None:
    cat = default_catalogue()
    printed = cat.part("link_220")
    assert printed.mass_source == "estimated"
    assert "mass_kg" in printed.estimated and "inertia_kgm2" in printed.estimated
    assert "mass_kg" not in cat.part("ka75_actuator").estimated


@pytest.mark.parametrize("name", sorted(default_catalogue().parts))
def test_inertia_is_physical(name: str) -> None:
    inertial = default_catalogue().part(name).inertial
    inertia = np.array(inertial.inertia_kgm2)
    np.testing.assert_allclose(inertia, inertia.T)
    principal = np.linalg.eigvalsh(inertia)
    assert (principal > 0).all()
    # Triangle inequality of principal moments holds for any real body.
    assert principal[0] + principal[1] >= principal[2] * (1 - 1e-12)


def test_actuator_sizes_follow_the_paper() -> None:
    cat = default_catalogue()
    (h_cyl,) = cat.part("ka75_actuator").primitives
    (l_cyl,) = cat.part("ka58_actuator").primitives
    assert h_cyl.size_m[0] * 2 == pytest.approx(0.075)
    assert l_cyl.size_m[0] * 2 == pytest.approx(0.058)


def test_a_data_file_adds_a_longer_link_and_an_actuator(tmp_path) -> None:  # type: ignore[no-untyped-def]
    extra = tmp_path / "long.yaml"
    extra.write_text(
        """
parts:
  link_400:
    role: link
    material: pla_printed
    primitives:
      - {shape: box, size: [0.43, 0.04, 0.02], xyz: [0.2, 0, 0.01]}
actuators:
  M:
    name: KA-66 (hypothetical)
    actuator: ka58_actuator
    casing_in: l_casing_in
    casing_out: l_casing_out
    twist_unit: l_twist_unit
    rated_speed_rpm: 15
    nominal_torque_nm: 6
    peak_torque_nm: 12
    epsilon: 3
unit_types:
  5: {port: Ip1, x01: 0.0, z01: 0.074, z12: 0.073, link: link_400, x23: 0.4}
"""
    )
    cat = load_catalogue([extra])
    seq = parse_sequence("H5(port=30)-M1-L5", cat)
    urdf = sequence_to_urdf(seq, catalogue=cat)
    assert '<origin xyz="0.4 0 0" rpy="0.5235987755982988 0 0"/>' in urdf
    from common.model.assembly import rule_violations

    assert rule_violations(seq, cat) == []  # M sits between H and L by peak torque
    assert rule_violations(parse_sequence("H1-L1-M1", cat), cat)[0].rule == 1


def test_bad_catalogue_names_the_value(tmp_path) -> None:  # type: ignore[no-untyped-def]
    bad = tmp_path / "bad.yaml"
    bad.write_text("parts:\n  p:\n    role: wheel\n    primitives: [{shape: box, size: [1,1,1]}]\n")
    with pytest.raises(CatalogueError, match=re.escape("parts.p.role = 'wheel'")):
        load_catalogue([bad])
    bad.write_text("unit_types:\n  6: {x01: 0, z01: zero, z12: 0.07}\n")
    with pytest.raises(
        CatalogueError, match=re.escape("unit_types.6.z01 = 'zero': expected a finite number")
    ):
        load_catalogue([bad])
