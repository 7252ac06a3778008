"""The planner: collision-free motion planning, IK and jerk-limited timing (docs/planner.md).

- :mod:`.model`: the arm from URDF/SRDF text, with its limits;
- :mod:`.spheres` and :mod:`.collision`: cheap sphere bounds, then coal distances near
  contact; clearance of states and conservative-advancement motion checks;
- :mod:`.ik`: damped least squares with seeded restarts;
- :mod:`.roadmap`: a lazy, seeded roadmap tried before OMPL, which learns the cell;
- :mod:`.planning`: straight line, roadmap, then OMPL in joint space, and shortcutting;
- :mod:`.timing`: blended ruckig segments and the RNEA torque check;
- :mod:`.motion`: one request end to end; :mod:`.service`: the Zenoh service;
  ``cli``: ``moirs planner``.
"""
