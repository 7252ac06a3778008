"""The discovery service: enumerate the CAN chain over LSS and publish its sequence.

- :mod:`.lss_master`: the LSS (CiA 305) master that finds the one unconfigured module the
  bus switches leave reachable, and gives it the next node id;
- :mod:`.scanner`: the detected chain: identity and descriptor over SDO, heartbeats,
  lost modules;
- :mod:`.service`: the loop (probe the chain's end, watch heartbeats and bus state) and the
  Zenoh side (``discovery/sequence`` put and queryable, one liveliness token per module);
  ``cli``: ``moirs discovery``.

The object map it reads is in :mod:`common.canbus.objects` and docs/can-protocol.md.
"""
