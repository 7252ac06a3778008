"""The planner: collision-free motion planning, IK and jerk-limited timing (docs/planner.md).

- :mod:`.model`: the arm from URDF/SRDF text, with its limits;
- :mod:`.collision`: clearance of states and conservative-advancement motion checks;
- :mod:`.ik`: damped least squares with seeded restarts;
- :mod:`.planning`: OMPL in joint space, with a straight-line fast path and shortcutting;
- :mod:`.timing`: blended ruckig segments and the RNEA torque check;
- :mod:`.motion`: one request end to end; :mod:`.service`: the Zenoh service.
"""
