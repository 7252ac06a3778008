"""The MCAP recorder (``moirs record``) and replay (``moirs replay``)."""
