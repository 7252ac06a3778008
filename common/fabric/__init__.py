"""The fabric between the services: keys, messages, the shape of a service, Zenoh, errors.

- :mod:`common.fabric.keys`: every Zenoh key expression, built from the robot name.
- :mod:`common.fabric.messages`: one frozen dataclass per JSON message.
- :mod:`common.fabric.validation`: strict JSON decoding (finite numbers, nesting depth) and
  JSON Schema validation (``schemas/*.json``), compiled once.
- :mod:`common.fabric.service`: ``Service``, ``LatestValues`` and the client helpers ``put``
  and ``request``.
- :mod:`common.fabric.rejections`: rejection logs, one line per key per second with a count.
- :mod:`common.fabric.session`: ``service_cli`` and ``open_client``: one clean line, status 1,
  when the router cannot be reached or nobody answers.
- :mod:`common.fabric.zenoh_conf`: the ``--mode/--connect/--listen/--config`` flags and the
  embedded router.
- :mod:`common.fabric.exceptions`: one exception base per subsystem, under ``MoirsError``.
- :mod:`common.fabric.cli_types` and :mod:`common.fabric.closing`: argparse types and the
  ``with`` mixin that every command and service shares.
"""
