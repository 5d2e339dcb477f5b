"""Shared test setup: headless rendering on the CPU before anything imports mujoco."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")


import importlib.util  # noqa: E402
from collections.abc import Callable  # noqa: E402
from pathlib import Path  # noqa: E402
from types import ModuleType  # noqa: E402
from typing import TYPE_CHECKING  # noqa: E402

import pytest  # noqa: E402

if TYPE_CHECKING:
    from stiffflop_mj.calibration import Recording

_EXPERIMENTS = Path(__file__).resolve().parent.parent / "experiments"


@pytest.fixture
def experiment_script() -> Callable[[str], ModuleType]:
    """Loads experiments/<name>.py as a module (the scripts are not part of the package)."""

    def load(name: str) -> ModuleType:
        spec = importlib.util.spec_from_file_location(name, _EXPERIMENTS / f"{name}.py")
        assert spec is not None and spec.loader is not None
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        return module

    return load


@pytest.fixture
def no_figures(monkeypatch: pytest.MonkeyPatch) -> None:
    """Experiments without their matplotlib figures, for tests that check other outputs (the figures cost
    most of a small experiment's time; tests/test_experiment.py checks them)."""
    from stiffflop_mj.viz import plots

    monkeypatch.setattr(plots, "experiment_figures", lambda *args, **kwargs: [])


@pytest.fixture(scope="session")
def quick_tip(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A finished kinematic tip experiment, 3 runs x 15 trials on one worker: the output folder that the
    analysis scripts (``experiments/local_search.py``, ``final_choice.py``) read and do not change."""
    from stiffflop_mj.cli.main import main

    out = tmp_path_factory.mktemp("quick_tip") / "tip"
    args = ["experiment", "tip", "--backend", "kinematic", "--runs", "3", "--iterations", "15", "--workers", "1",
            "--no-video", "--no-progress", "--out", str(out)]  # fmt: skip
    assert main(args) == 0
    return out


@pytest.fixture(scope="module")
def noload() -> "Recording":
    """The NoLoad recording of the real module, read once per test module."""
    from stiffflop_mj import data_path
    from stiffflop_mj.calibration import read_recording

    return read_recording(data_path("stiff-flop-module") / "NoLoad.mat")


@pytest.fixture(scope="module")
def load1() -> "Recording":
    """The Load1 recording of the real module (tip force and moment), read once per test module."""
    from stiffflop_mj import data_path
    from stiffflop_mj.calibration import read_recording

    return read_recording(data_path("stiff-flop-module") / "Load1.mat")
