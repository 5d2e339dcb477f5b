"""`stiffflop list`: the available experiments."""

from stiffflop_mj.experiments.runner import add_list_arguments as add_arguments
from stiffflop_mj.experiments.runner import run_list as run

__all__ = ["add_arguments", "run"]
