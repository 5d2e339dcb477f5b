"""stiffflop_mj: the STIFF-FLOP soft surgical arm in MuJoCo, and skill transfer from demonstration.

Layers, lowest first (imports only run downward): ``kinematics`` (pure numpy), ``physics`` (MuJoCo),
``learning`` (no robot code), ``transfer``; then the edges: ``viz``, ``envs``, ``experiments``,
``teleop``, ``cli``.
"""

from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

try:
    __version__ = version("stiffflop-mj")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0.2.0"

# Package data: inside an installed wheel under stiffflop_mj/data/, in a source tree at the top level.
_SOURCE_DATA = {"tasks": ("experiments", "tasks"), "models": ("models",),
                "stiff-flop-module": ("data", "stiff-flop-module")}


def data_path(kind: str) -> Path:
    """Folder of the shipped package data ``kind`` ('tasks', 'models' or 'stiff-flop-module', the real module's
    recordings with their LICENCE), installed or in a source tree."""
    if kind not in _SOURCE_DATA:
        raise ValueError(f"kind: expected one of {sorted(_SOURCE_DATA)}, got {kind!r}")
    here = Path(__file__).resolve().parent
    installed = here / "data" / kind
    if installed.is_dir():
        return installed
    return here.parent.joinpath(*_SOURCE_DATA[kind])


__all__ = ["__version__", "data_path"]
