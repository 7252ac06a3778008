"""CAN and CANopen shared by the simulator, discovery and the actuator bus.

- :mod:`common.canbus.objects`: the object map of a joint module (docs/can-protocol.md).
- :mod:`common.canbus.zenoh_bus`: the python-can ``zenoh`` interface.
- :mod:`common.canbus.busload`: frame lengths and bus load at a cycle rate.
- :mod:`common.canbus.cia402`: the CiA 402 state machine, shared by drive and master.
- :mod:`common.canbus.args`: the shared ``--can-interface``/``--can-channel`` flags.
"""
