"""The ``stiffflop`` command line: one module per command, the command table in ``main``."""

from stiffflop_mj.cli.main import COMMANDS, main

__all__ = ["COMMANDS", "main"]
