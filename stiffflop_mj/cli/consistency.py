"""`stiffflop consistency`."""

from stiffflop_mj.physics.consistency import add_arguments, run

__all__ = ["add_arguments", "run"]
