"""`stiffflop sweep`."""

from stiffflop_mj.experiments.sweep import add_arguments, run

__all__ = ["add_arguments", "run"]
