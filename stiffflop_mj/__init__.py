"""stiffflop_mj: the STIFF-FLOP soft surgical arm in MuJoCo, and skill transfer from demonstration."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("stiffflop-mj")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0.1.0"

__all__ = ["__version__"]
