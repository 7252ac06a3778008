"""Hardware simulator: a chain of CANopen joint modules on a python-can bus.

See :class:`simulator.chain.SimChain` (the chain and its faults) and
:class:`simulator.module.SimModule` (one module); ``moirs sim`` runs it as a process.
"""

from simulator.chain import Faults, SimChain
from simulator.module import SimModule

__all__ = ["Faults", "SimChain", "SimModule"]
