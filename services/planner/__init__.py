"""The planner: collision-free motion planning, IK and jerk-limited timing (docs/planner.md).

- :mod:`.model`: the arm from URDF/SRDF text, with its limits;
- :mod:`.spheres`, :mod:`.bounds` and :mod:`.collision`: sphere bounds (a compiled loop),
  then coal distances near contact; clearance of states and conservative-advancement
  motion checks;
- :mod:`.ik`: :mod:`common.model.algorithm.ik` (compiled damped Gauss-Newton, seeded restarts) with
  the planner's collision check and errors;
- :mod:`.escape`: the certified way out of a start inside the padding;
- :mod:`.roadmap`: a lazy, seeded roadmap tried before OMPL, which learns the cell;
- :mod:`.planning`: straight line, roadmap, then OMPL in joint space, and shortcutting;
- :mod:`.timing`: blended ruckig segments and the RNEA torque check;
- :mod:`.motion`: one request end to end; :mod:`.reply`: the reply's bytes, checked
  without walking every point; :mod:`.service`: the Zenoh service;
  ``cli``: ``moirs planner``.
"""
