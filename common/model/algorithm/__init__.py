"""Algorithms over a built arm (a :class:`common.model.robot.Robot`), as free functions.

As pinocchio keeps ``algorithm/`` beside ``multibody/``: the description of the arm stays in
:mod:`common.model`; what is computed on it lives here.

- :mod:`common.model.algorithm.dynamics`: rigid-body dynamics (gravity, RNEA, mass matrix),
  built once per arm, reusing one ``pin.Data``.
- :mod:`common.model.algorithm.margins`: the static torque margins against the actuators.
- :mod:`common.model.algorithm.ik`: inverse kinematics, full pose or position, many seeds;
  its compiled inner loop is :mod:`common.model.algorithm.ik_loop` (numba).
- :mod:`common.model.algorithm.clearance`: self-clearance of a pose and the rest pose (where
  an assembled arm can physically power up).
"""
