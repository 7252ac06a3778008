"""URDF generation: one link per physical part, primitives only, no mesh files.

For unit ``i`` of a sequence the links are, base side first::

    j{i}_twist --fixed j{i}_pivot--> j{i}_casing_in --fixed--> j{i}_actuator
                                     j{i}_casing_in --revolute joint_{i}--> j{i}_casing_out
                                     j{i}_casing_out --fixed--> j{i}_link   (unit types 3, 4)

``base_link`` (the base frame, unit 1's input frame) and ``tool`` (the last unit's
output frame) are frames only: they carry no part, so no inertial.

Joint origins reproduce eqs. 4-6 exactly, one elementary rotation each, so the
URDF and :mod:`common.model.kinematics` agree to rounding. The robot is named
``mod<n>_<name>`` after the paper's convention (section 4.4).

Joint limits: velocity from the rated speed (rpm -> rad/s), effort from the peak
torque, position +-``position_limit_deg`` of the catalogue (170° by default).
"""

from __future__ import annotations

import functools
import math
import re

from common.model.catalogue import Catalogue, Part, Primitive, default_catalogue
from common.model.kinematics import joint_names
from common.model.sequence import Sequence, format_sequence

__all__ = ["link_names", "robot_name", "sequence_to_urdf"]

_NAME_RE = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.-]*$")
_COLOURS = {
    "actuator": "0.15 0.15 0.17 1",
    "casing_in": "0.93 0.55 0.14 1",
    "casing_out": "0.93 0.55 0.14 1",
    "twist": "0.25 0.55 0.85 1",
    "link": "0.80 0.80 0.78 1",
}


def _f(x: float) -> str:
    # repr() is the shortest string that round-trips, so the URDF carries the exact doubles.
    return "0" if x == 0 else repr(float(x))


def robot_name(sequence: Sequence, name: str = "arm") -> str:
    if not _NAME_RE.match(name):
        raise ValueError(f"robot name {name!r}: expected letters, digits, '_', '.' or '-'")
    return f"mod{sequence.dof}_{name}"


def link_names(sequence: Sequence, catalogue: Catalogue | None = None) -> list[tuple[str, str]]:
    """(link name, part name) for every part link, base first."""
    cat = catalogue or default_catalogue()
    out = []
    for i, unit in enumerate(sequence.units, start=1):
        act = cat.actuators[unit.kind]
        out += [
            (f"j{i}_twist", act.twist_unit),
            (f"j{i}_casing_in", act.casing_in),
            (f"j{i}_actuator", act.actuator),
            (f"j{i}_casing_out", act.casing_out),
        ]
        link = cat.unit_types[unit.k].link
        if link is not None:
            out.append((f"j{i}_link", link))
    return out


def _geometry(prim: Primitive) -> str:
    if prim.shape == "box":
        return f'<box size="{_f(prim.size_m[0])} {_f(prim.size_m[1])} {_f(prim.size_m[2])}"/>'
    if prim.shape == "cylinder":
        return f'<cylinder radius="{_f(prim.size_m[0])}" length="{_f(prim.size_m[1])}"/>'
    return f'<sphere radius="{_f(prim.size_m[0])}"/>'


@functools.lru_cache(maxsize=256)
def _part_body(part: Part) -> str:
    """The inside of a <link> for a part; parts are immutable, so cache the XML."""
    inertial = part.inertial
    c = inertial.com_m
    i = inertial.inertia_kgm2
    lines = [
        "    <inertial>",
        f'      <origin xyz="{_f(c[0])} {_f(c[1])} {_f(c[2])}" rpy="0 0 0"/>',
        f'      <mass value="{_f(inertial.mass_kg)}"/>',
        f'      <inertia ixx="{_f(i[0][0])}" ixy="{_f(i[0][1])}" ixz="{_f(i[0][2])}" '
        f'iyy="{_f(i[1][1])}" iyz="{_f(i[1][2])}" izz="{_f(i[2][2])}"/>',
        "    </inertial>",
    ]
    for prim in part.primitives:
        x, y, z = prim.xyz_m
        r, p, yaw = prim.rpy_rad
        origin = f'<origin xyz="{_f(x)} {_f(y)} {_f(z)}" rpy="{_f(r)} {_f(p)} {_f(yaw)}"/>'
        geom = _geometry(prim)
        lines += [
            f"    <visual>{origin}<geometry>{geom}</geometry>"
            f'<material name="{part.role}"/></visual>',
            f"    <collision>{origin}<geometry>{geom}</geometry></collision>",
        ]
    return "\n".join(lines)


def _fixed(
    name: str,
    parent: str,
    child: str,
    xyz: tuple[float, float, float],
    rpy: tuple[float, float, float],
) -> str:
    return (
        f'  <joint name="{name}" type="fixed"><parent link="{parent}"/><child link="{child}"/>'
        f'<origin xyz="{_f(xyz[0])} {_f(xyz[1])} {_f(xyz[2])}" '
        f'rpy="{_f(rpy[0])} {_f(rpy[1])} {_f(rpy[2])}"/></joint>'
    )


def sequence_to_urdf(
    sequence: Sequence, name: str = "arm", catalogue: Catalogue | None = None
) -> str:
    """The URDF text of a parsed sequence (check the assembly rules before, if wanted)."""
    cat = catalogue or default_catalogue()
    names = joint_names(sequence.dof)
    out = [
        '<?xml version="1.0"?>',
        f"<!-- moirs: {format_sequence(sequence)} -->",
        f'<robot name="{robot_name(sequence, name)}">',
    ]
    out += [
        f'  <material name="{role}"><color rgba="{rgba}"/></material>'
        for role, rgba in _COLOURS.items()
    ]
    out.append('  <link name="base_link"/>')
    parent = "base_link"
    carry_x, carry_port = 0.0, 0.0  # the previous unit's eq. 6 (x23, port)
    for i, unit in enumerate(sequence.units, start=1):
        act = cat.actuators[unit.kind]
        ut = cat.unit_types[unit.k]

        def link(link_name: str, part_name: str) -> None:
            out.append(f'  <link name="{link_name}">\n{_part_body(cat.part(part_name))}\n  </link>')

        link(f"j{i}_twist", act.twist_unit)
        # RotX(port) leaves x01 along x unchanged, so eq. 6 then eq. 4's x01 is one origin.
        out.append(
            _fixed(
                f"j{i}_mount", parent, f"j{i}_twist", (carry_x + ut.x01_m, 0, 0), (carry_port, 0, 0)
            )
        )
        link(f"j{i}_casing_in", act.casing_in)
        out.append(
            _fixed(
                f"j{i}_pivot",
                f"j{i}_twist",
                f"j{i}_casing_in",
                (0, 0, ut.z01_m),
                (0, math.radians(unit.pivot_deg), 0),
            )
        )
        link(f"j{i}_actuator", act.actuator)
        out.append(
            _fixed(
                f"j{i}_actuator_mount", f"j{i}_casing_in", f"j{i}_actuator", (0, 0, 0), (0, 0, 0)
            )
        )
        link(f"j{i}_casing_out", act.casing_out)
        lim = act.position_limit_rad
        out.append(
            f'  <joint name="{names[i - 1]}" type="revolute"><parent link="j{i}_casing_in"/>'
            f'<child link="j{i}_casing_out"/><origin xyz="0 0 {_f(ut.z12_m)}" rpy="0 0 0"/>'
            f'<axis xyz="0 0 1"/><limit lower="{_f(-lim)}" upper="{_f(lim)}" '
            f'effort="{_f(act.peak_torque_nm)}" velocity="{_f(act.velocity_limit_rad_s)}"/></joint>'
        )
        parent = f"j{i}_casing_out"
        if ut.link is not None:
            link(f"j{i}_link", ut.link)
            out.append(_fixed(f"j{i}_link_mount", parent, f"j{i}_link", (0, 0, 0), (0, 0, 0)))
            parent = f"j{i}_link"
        carry_x, carry_port = ut.x23_m, math.radians(unit.port_deg)
    out.append('  <link name="tool"/>')
    out.append(_fixed("tool_mount", parent, "tool", (carry_x, 0, 0), (carry_port, 0, 0)))
    out.append("</robot>\n")
    return "\n".join(out)
