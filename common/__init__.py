"""Shared ground of moirs: the module catalogue, the sequence notation, kinematics,
URDF generation, message types, and the Zenoh, CAN and MCAP helpers.

Heavy dependencies (pinocchio, Zenoh) are imported only by the modules that need
them, so ``import common.sequence`` stays cheap.
"""
