"""Hardware simulator: a chain of CANopen joint modules on a python-can bus.

- :mod:`.chain`: :class:`SimChain`, the chain with its bus switches (a module is reachable
  only once every module upstream has a node id), plug/unplug and fault injection;
- :mod:`.module`: :class:`SimModule`, one module: a canopen ``LocalNode`` with the object map;
- :mod:`.lss`: the LSS (CiA 305) responder that ``LocalNode`` lacks;
- :mod:`.drive402`: the CiA 402 drive in cyclic synchronous position mode;
- :mod:`.dynamics` and :mod:`.twin`: the whole arm integrated with pinocchio ABA at 1 kHz,
  each joint a saturating position servo, feeding the drives;
- :mod:`.control`: ``sim/plug`` and ``sim/unplug`` over Zenoh; ``cli``: ``moirs sim``.
"""

from simulator.chain import Faults, SimChain
from simulator.module import SimModule

__all__ = ["Faults", "SimChain", "SimModule"]
