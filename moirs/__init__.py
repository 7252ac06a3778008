"""moirs: plug-and-play software stack for modular, reconfigurable robot arms.

The command line lives in :mod:`moirs.cli`; the libraries live in the top-level
packages ``common`` (catalogue, kinematics, messages, Zenoh/MCAP helpers),
``simulator`` and ``services``.
"""

__version__ = "0.1.0"
