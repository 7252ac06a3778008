"""Task-based design: which arm to build for a cell, from the modules on the shelf (issue 16).

``moirs design`` searches the assemblies an inventory allows for the one that reaches every
target of a scene, collision-free and within its torques, at the least cost (docs/design.md).

- :mod:`.inventory`: the inventory (``H:3,L:3,links:3``) and the twist values to try;
- :mod:`.enumerate`: the assemblies, by class (modules and mass), with the rules and symmetries;
- :mod:`.reach`: cheap reach bounds of an arm and of a whole class, before any IK;
- :mod:`.task` and :mod:`.evaluate`: the targets; one candidate against the task: IK,
  collision, torque, the timed tour;
- :mod:`.search`: class by class, exhaustive search of small classes, :mod:`.ga` (a genetic
  algorithm and a hill climb) for large ones, on every core, deterministic for a seed;
- :mod:`.report`: the ranked result as text or JSON; :mod:`.picture`: ``--render``;
  :mod:`.plug`: the winner into ``moirs up``.
"""
