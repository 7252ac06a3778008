"""The arm: from the module catalogue to the model info, with no Zenoh and no CAN.

Read in this order, which is the order of the paper:

- :mod:`common.model.catalogue`: actuators, casings, twist units and link modules, as data
  (``catalogue/default.yaml``).
- :mod:`common.model.sequence`: the sequence notation (design.md §1), parsing and formatting.
- :mod:`common.model.assembly`: the assembly rules (paper section 3) and the twist grid.
- :mod:`common.model.kinematics`: paper eqs. 3-10 as free functions over an immutable model.
- :mod:`common.model.urdf`: one URDF link per physical part, primitives only.
- :mod:`common.model.robot`: the URDF as a pinocchio model, data and geometry.
- :mod:`common.model.algorithm`: what is computed on a built arm: dynamics, torque margins,
  inverse kinematics, self-clearance and the rest pose.
- :mod:`common.model.srdf`: the group, the home state and the collision matrix.
  The matrix is computed in :mod:`common.model.self_collision` (MoveIt's rules) and
  :mod:`common.model.self_collision_shapes` (spheres, symmetry, coal's distance).
- :mod:`common.model.limits`: the limits and controller file.
- :mod:`common.model.dh` and :mod:`common.model.dh_sequence`: DH tables, DH <-> sequence
  (the batched search in :mod:`common.model.dh_search`).
- :mod:`common.model.model_info`: the payload of ``model/info`` and ``moirs info --json``.
- :mod:`common.model.model`: everything above for one sequence, in one call.
- :mod:`common.model.scene`: obstacles around the arm (``scenes/farm_cell.json``).

Heavy dependencies (pinocchio, coal) are imported only by the modules that need them, so
``import common.model.sequence`` stays cheap.
"""
