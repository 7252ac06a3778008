"""The moirs services: one package each, each with a ``main(conf, args)`` and a ``cli.py``."""
