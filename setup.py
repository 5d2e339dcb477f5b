"""Build hook: ship the top-level ``models/*.xml``, ``experiments/tasks/*.json`` and the module recordings
``data/stiff-flop-module/*`` (with their LICENCE and README) inside the wheel.

The source tree keeps them at the top level; a built package holds them under ``stiffflop_mj/data/models``,
``stiffflop_mj/data/tasks`` and ``stiffflop_mj/data/stiff-flop-module``, where ``stiffflop_mj.data_path``
looks first. An editable install copies
nothing, so it reads the source tree. All metadata lives in pyproject.toml.
"""

from __future__ import annotations

import shutil
from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py

ROOT = Path(__file__).resolve().parent
# destination folder under stiffflop_mj/data -> (source folder relative to ROOT, file pattern)
PACKAGE_DATA = {"models": ("models", "*.xml"), "tasks": ("experiments/tasks", "*.json"),
                "stiff-flop-module": ("data/stiff-flop-module", "*")}


def data_files() -> list[tuple[Path, Path]]:
    """(source, destination relative to the build folder) of every shipped data file, sorted."""
    pairs = []
    for kind, (folder, pattern) in PACKAGE_DATA.items():
        sources = sorted((ROOT / folder).glob(pattern))
        if not sources:
            raise FileNotFoundError(f"{ROOT / folder}: no {pattern} files to ship as package data {kind!r}")
        pairs += [(src, Path("stiffflop_mj", "data", kind, src.name)) for src in sources]
    return pairs


class BuildPyWithData(build_py):
    """build_py that also copies the shipped models and task files into stiffflop_mj/data/."""

    def run(self) -> None:
        if not self.editable_mode:  # a stale build folder would ship modules removed from the source
            shutil.rmtree(Path(self.build_lib) / "stiffflop_mj", ignore_errors=True)
        super().run()
        if self.editable_mode:
            return
        for src, rel in data_files():
            dst = Path(self.build_lib) / rel
            dst.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(src, dst)

    def get_outputs(self, include_bytecode: bool = True) -> list[str]:
        outputs = super().get_outputs(include_bytecode)
        if self.editable_mode:
            return outputs
        return outputs + [str(Path(self.build_lib) / rel) for _, rel in data_files()]


setup(cmdclass={"build_py": BuildPyWithData})
