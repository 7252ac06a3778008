"""The MCAP recorder (``moirs record``) and replay (``moirs replay``).

- :mod:`.mcap_log`: the MCAP writer: one channel per key, schemas, integer-ns times;
- :mod:`.record`: the Zenoh subscriber (samples and liveliness) feeding a writer thread;
- :mod:`.recover`: a cut-off file (after a SIGKILL) to a valid, indexed one;
- :mod:`.replay`: republish a recording with its timing, scaled, or as fast as possible.
"""
