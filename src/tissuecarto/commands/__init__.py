"""Subcommands of the ``tissuecarto`` CLI, one module each (see :mod:`tissuecarto.cli`)."""
