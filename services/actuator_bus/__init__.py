"""The actuator bus: executes trajectories on CiA 402 drives over CAN (docs/actuator-bus.md).

- :mod:`~services.actuator_bus.motion`: the bus model, trajectory checks, setpoint generators;
- :mod:`~services.actuator_bus.drives`: the CANopen master (bring-up, PDOs, watchdogs);
- :mod:`~services.actuator_bus.streamer`: the timing loop;
- :mod:`~services.actuator_bus.executor`: states, faults and stops on top of them;
- :mod:`~services.actuator_bus.service`: the Zenoh keys; ``cli``: ``moirs actuator-bus``.
"""
