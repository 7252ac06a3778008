"""The actuator bus: executes trajectories on CiA 402 drives over CAN (docs/actuator-bus.md).

- :mod:`~services.actuator_bus.limits`: the model it drives, verified against the chain on the
  bus, and each joint's limits from the drive's identity;
- :mod:`~services.actuator_bus.check`: the check every trajectory passes before anything moves;
- :mod:`~services.actuator_bus.motion`: setpoint generators (hold, checked path, ruckig stop);
- :mod:`~services.actuator_bus.drives`: the CANopen master (bring-up, PDOs, watchdogs);
- :mod:`~services.actuator_bus.watchdog`: module loss, measured between receive timestamps;
- :mod:`~services.actuator_bus.streamer`: the timing loop;
- :mod:`~services.actuator_bus.executor`: states, faults and stops on top of them;
  :mod:`~services.actuator_bus.bringup` its bring-up worker, :mod:`.restart` its marker;
- :mod:`~services.actuator_bus.intake`: ``bus/trajectory`` and ``bus/stop``, puts and queries,
  the stop first; :mod:`.decoder` decodes large trajectories in a child process;
- :mod:`~services.actuator_bus.intruder`: another master's frames on the CAN bus are an alarm;
- :mod:`~services.actuator_bus.service`: the Zenoh keys; ``cli``: ``moirs actuator-bus``;
- :mod:`~services.actuator_bus.client`: put a trajectory and wait for the bus's answer.
"""
