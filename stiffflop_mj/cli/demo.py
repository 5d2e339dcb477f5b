"""`stiffflop demo`."""

from stiffflop_mj.transfer.demonstration import add_arguments, run

__all__ = ["add_arguments", "run"]
