"""`stiffflop render`."""

from stiffflop_mj.viz.render import add_arguments, run

__all__ = ["add_arguments", "run"]
