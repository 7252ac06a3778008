"""Sub-commands of the ``moirs`` console script that belong to no single service."""
