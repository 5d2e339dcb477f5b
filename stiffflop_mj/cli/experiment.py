"""`stiffflop experiment`."""

from stiffflop_mj.experiments.runner import add_arguments, run

__all__ = ["add_arguments", "run"]
