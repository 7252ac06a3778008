"""Shared ground of moirs, in three rooms:

- :mod:`common.model`: the arm, from the module catalogue to the model info (paper eqs. 3-10,
  URDF, dynamics, SRDF, limits, DH). No Zenoh, no CAN.
- :mod:`common.fabric`: what the services share on the wire: keys, messages and schemas, the
  shape of a service, Zenoh configuration and the errors.
- :mod:`common.canbus`: CAN and CANopen: the object map, the ``zenoh`` python-can interface,
  CiA 402 and bus load.
"""
