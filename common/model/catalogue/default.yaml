# The MOIRs Mark-2 module catalogue (paper section 2, Table 1, section 3.1).
#
# Every number is tagged with where it comes from:
#   source: paper      -> taken from the paper (Table 1, section 3.1, section 4.4)
#   source: estimated  -> our estimate; the paper gives none. Geometry is sized from the
#                         actuators (KA-75+ about 75 mm across, KA-58 about 58 mm); the
#                         3-D printed PLA parts get their mass from that geometry.
#
# Units: metres, kilograms, kg/m^3, degrees for angles in grids and limits, rpm, N m.
#
# Frames (see docs/catalogue.md):
#   twist part   : the unit's pivot-base frame = input port frame moved by x01 along x
#   casing_in,
#   actuator     : the pivot frame (after the pivot rotation about y), z on the actuator axis
#   casing_out,
#   link         : the joint frame (after the joint rotation about z), at the output face
#
# Add parts with a data file of the same shape (see `load_catalogue(extra=...)`):
# a new actuator letter, or a unit type with a longer link, needs no code change.

schema: moirs-catalogue/1
materials:
  pla_printed:
    # PLA is 1240 kg/m^3 solid; printed parts with walls and ~30 % infill weigh
    # about 45 % of solid. Our primitives are solid envelopes of hollow casings.
    density_kg_m3: 560
    source: estimated

twist_grid:
  pivot_deg: {min: -45, max: 90, step: 15, source: paper}   # section 2.1.1
  port_deg: {step: 30, source: paper}                      # 12 holes, section 2.1.1

parts:
  # --- actuators: mass from Table 1; envelope sizes estimated ---
  ka75_actuator:
    role: actuator
    mass_kg: {value: 0.57, source: paper}
    primitives:
      - {shape: cylinder, radius: 0.0375, length: 0.052, xyz: [0, 0, 0.035], source: estimated}
  ka58_actuator:
    role: actuator
    mass_kg: {value: 0.357, source: paper}
    primitives:
      - {shape: cylinder, radius: 0.029, length: 0.046, xyz: [0, 0, 0.040], source: estimated}

  # --- input casings (fixed side, carry the pivot bosses) ---
  h_casing_in:
    role: casing_in
    material: pla_printed
    primitives:
      - {shape: cylinder, radius: 0.0400, length: 0.022, xyz: [0, 0, -0.002], source: estimated}
      - {shape: box, size: [0.024, 0.006, 0.024], xyz: [0, 0.0430, 0], source: estimated}
      - {shape: box, size: [0.024, 0.006, 0.024], xyz: [0, -0.0430, 0], source: estimated}
  l_casing_in:
    role: casing_in
    material: pla_printed
    primitives:
      - {shape: cylinder, radius: 0.0315, length: 0.026, xyz: [0, 0, 0.004], source: estimated}
      - {shape: box, size: [0.020, 0.006, 0.020], xyz: [0, 0.0345, 0], source: estimated}
      - {shape: box, size: [0.020, 0.006, 0.020], xyz: [0, -0.0345, 0], source: estimated}

  # --- output casings (rotate with the joint; 12 threaded holes) ---
  h_casing_out:
    role: casing_out
    material: pla_printed
    primitives:
      - {shape: cylinder, radius: 0.0400, length: 0.012, xyz: [0, 0, -0.006], source: estimated}
  l_casing_out:
    role: casing_out
    material: pla_printed
    primitives:
      - {shape: cylinder, radius: 0.0315, length: 0.010, xyz: [0, 0, -0.005], source: estimated}

  # --- adaptive twist units: a base plate and a fork that holds the pivot ---
  h_twist_unit:
    role: twist
    material: pla_printed
    primitives:
      - {shape: box, size: [0.070, 0.104, 0.012], xyz: [0, 0, 0.006], source: estimated}
      - {shape: box, size: [0.030, 0.006, 0.068], xyz: [0, 0.0490, 0.046], source: estimated}
      - {shape: box, size: [0.030, 0.006, 0.068], xyz: [0, -0.0490, 0.046], source: estimated}
  l_twist_unit:
    role: twist
    material: pla_printed
    primitives:
      - {shape: box, size: [0.056, 0.086, 0.012], xyz: [0, 0, 0.006], source: estimated}
      - {shape: box, size: [0.026, 0.006, 0.068], xyz: [0, 0.0405, 0.046], source: estimated}
      - {shape: box, size: [0.026, 0.006, 0.068], xyz: [0, -0.0405, 0.046], source: estimated}

  # --- link module: x23 = 0.22 m between its two perpendicular ports ---
  link_220:
    role: link
    material: pla_printed
    primitives:
      - {shape: box, size: [0.250, 0.040, 0.020], xyz: [0.110, 0, 0.010], source: estimated}

actuators:
  H:
    name: KA-75+
    actuator: ka75_actuator
    casing_in: h_casing_in
    casing_out: h_casing_out
    twist_unit: h_twist_unit
    rated_speed_rpm: {value: 12.2, source: paper}
    nominal_torque_nm: {value: 12.0, source: paper}
    peak_torque_nm: {value: 30.5, source: paper}
    epsilon: {value: 3, source: paper}
    # The chain's flat flex cable runs through the joint; we keep +-170 deg of travel.
    position_limit_deg: {value: 170, source: estimated}
    pid: {value: [2.0, 0.0, 0.05], source: paper}   # section 4.4
    product_code: 0x4B413735   # "KA75"
  L:
    name: KA-58
    actuator: ka58_actuator
    casing_in: l_casing_in
    casing_out: l_casing_out
    twist_unit: l_twist_unit
    rated_speed_rpm: {value: 20.3, source: paper}
    nominal_torque_nm: {value: 3.6, source: paper}
    peak_torque_nm: {value: 6.8, source: paper}
    epsilon: {value: 3, source: paper}
    position_limit_deg: {value: 170, source: estimated}
    pid: {value: [2.0, 0.0, 0.05], source: paper}
    product_code: 0x4B413538   # "KA58"

# Unit types, section 3.1 eqs. 7-10. Offsets in metres, all from the paper.
unit_types:
  1: {port: Ip1, x01: 0.0, z01: 0.074, z12: 0.073, link: null, source: paper}
  2: {port: Ip2, x01: -0.0297, z01: 0.075, z12: 0.073, link: null, source: paper}
  3: {port: Ip1, x01: 0.0, z01: 0.074, z12: 0.073, link: link_220, x23: 0.22, source: paper}
  4: {port: Ip2, x01: -0.0297, z01: 0.075, z12: 0.073, link: link_220, x23: 0.22, source: paper}
