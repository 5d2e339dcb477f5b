"""`stiffflop teleop`."""

from stiffflop_mj.teleop.session import add_arguments, run

__all__ = ["add_arguments", "run"]
