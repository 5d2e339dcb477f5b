"""The built package: the sdist builds a wheel holding every subpackage and the package data, and the
installed wheel runs its commands and environments from any directory (issue 22, item 3).

The wheel is built once per test session, the way ``python -m build`` does it: an sdist from a copy of
the checkout, then a wheel from that sdist, without network (``--no-build-isolation``).
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tarfile
import zipfile
from pathlib import Path

import pytest

import stiffflop_mj
from stiffflop_mj import data_path

ROOT = Path(__file__).resolve().parent.parent
PACKAGE = ROOT / "stiffflop_mj"
DATA_SOURCES = {"models": ROOT / "models", "tasks": ROOT / "experiments" / "tasks",
                "stiff-flop-module": ROOT / "data" / "stiff-flop-module"}
DATA_PATTERNS = {"models": "*.xml", "tasks": "*.json", "stiff-flop-module": "*"}
# Left out of the copy the sdist is made from: environments, caches and outputs.
COPY_IGNORE = shutil.ignore_patterns(
    ".git", ".venv", "build", "dist", "out", "*.egg-info", "__pycache__", ".pytest_cache", ".ruff_cache", "*.mp4"
)


def _run(cmd: list[str], *, cwd: Path, env: dict[str, str] | None = None, timeout_s: float = 300) -> str:
    """Runs cmd, failing the test with its output when it exits non-zero; returns stdout."""
    done = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout_s)
    assert done.returncode == 0, f"{' '.join(cmd)} exited {done.returncode}:\n{done.stdout}\n{done.stderr}"
    return done.stdout


def _source_modules() -> list[str]:
    """Every module of the source package as a wheel member name, e.g. 'stiffflop_mj/cli/main.py'."""
    return sorted(p.relative_to(ROOT).as_posix() for p in PACKAGE.rglob("*.py") if "__pycache__" not in p.parts)


def _shipped_data() -> dict[str, Path]:
    """Wheel member name -> source file of every shipped data file."""
    return {
        f"stiffflop_mj/data/{kind}/{src.name}": src
        for kind, folder in DATA_SOURCES.items()
        for src in sorted(folder.glob(DATA_PATTERNS[kind]))
    }


@pytest.fixture(scope="session")
def built(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """(sdist, wheel) built from a copy of the checkout: the sdist first, then the wheel from the sdist."""
    base = tmp_path_factory.mktemp("build")
    tree = base / "tree"
    shutil.copytree(ROOT, tree, ignore=COPY_IGNORE)
    dist = base / "dist"
    dist.mkdir()
    code = "import sys; from setuptools import build_meta; print(build_meta.build_sdist(sys.argv[1]))"
    sdist = dist / _run([sys.executable, "-c", code, str(dist)], cwd=tree).strip().splitlines()[-1]
    _run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "--quiet", "-w", str(dist),
          str(sdist)], cwd=base)
    wheels = sorted(dist.glob("stiffflop_mj-*.whl"))
    assert len(wheels) == 1, f"expected one wheel in {dist}, found {[w.name for w in wheels]}"
    return sdist, wheels[0]


def test_wheel_holds_every_subpackage_module_and_data_file(built: tuple[Path, Path]) -> None:
    _, wheel = built
    with zipfile.ZipFile(wheel) as zf:
        names = set(zf.namelist())
        missing = [m for m in _source_modules() if m not in names]
        assert not missing, f"{wheel.name} lacks modules {missing}"
        subpackages = sorted(p.parent.relative_to(ROOT).as_posix() for p in PACKAGE.rglob("__init__.py"))
        assert len(subpackages) >= 10, subpackages  # the package and its nine layer/edge packages
        data = _shipped_data()
        assert {"stiffflop_mj/data/models/scene.xml", "stiffflop_mj/data/tasks/tip.json",
                "stiffflop_mj/data/stiff-flop-module/LICENCE", "stiffflop_mj/data/stiff-flop-module/NoLoad.mat",
                "stiffflop_mj/data/stiff-flop-module/Load1.mat"} <= set(data)
        for member, src in data.items():
            assert member in names, f"{wheel.name} lacks {member}"
            assert zf.read(member) == src.read_bytes(), f"{member} in {wheel.name} differs from {src}"
        assert "stiffflop_mj/py.typed" in names
        assert not [n for n in names if n.startswith(("tests/", "experiments/", "models/"))]
        entry_points = next(n for n in names if n.endswith(".dist-info/entry_points.txt"))
        assert "stiffflop = stiffflop_mj.cli:main" in zf.read(entry_points).decode()


def test_sdist_holds_what_the_wheel_build_needs(built: tuple[Path, Path]) -> None:
    sdist, _ = built
    with tarfile.open(sdist) as tf:
        top = tf.getnames()[0].split("/")[0]
        names = {n.removeprefix(f"{top}/") for n in tf.getnames()}
    needed = {"pyproject.toml", "setup.py", "MANIFEST.in", "README.md", *_source_modules()}
    needed |= {src.relative_to(ROOT).as_posix() for src in _shipped_data().values()}
    assert not sorted(needed - names), f"{sdist.name} lacks {sorted(needed - names)}"


def test_data_path_reads_the_source_tree_when_not_built() -> None:
    # A source checkout (or an editable install) has no stiffflop_mj/data: the top-level folders are used.
    assert not (PACKAGE / "data").exists(), "stiffflop_mj/data must not exist in the source tree"
    if Path(stiffflop_mj.__file__).resolve().parent != PACKAGE:
        pytest.skip("stiffflop_mj is imported from an installed copy, not this checkout")
    for kind, folder in DATA_SOURCES.items():
        assert data_path(kind) == folder
    with pytest.raises(ValueError, match="kind"):
        data_path("meshes")


CHECK_INSTALLED = """
import sys
from pathlib import Path
import numpy as np
import stiffflop_mj
from stiffflop_mj import data_path, envs
site = Path(sys.argv[1]).resolve()
assert Path(stiffflop_mj.__file__).resolve().is_relative_to(site), stiffflop_mj.__file__
for kind in ("tasks", "models", "stiff-flop-module"):
    assert data_path(kind).resolve().is_relative_to(site), (kind, data_path(kind))
env = envs.load("tip")
env.reset()
step = env.step(np.zeros(env.action_spec().shape))
assert all(np.isfinite(v).all() for v in step.observation.values())
import gymnasium
from stiffflop_mj.envs.gym_adapter import ENV_ID
genv = gymnasium.make(ENV_ID)
genv.reset(seed=0)
obs, reward, *_ = genv.step(genv.action_space.sample())
assert np.isfinite(obs).all() and np.isfinite(reward)
import contextlib, io
from stiffflop_mj.cli.main import COMMANDS, main
for command in COMMANDS:  # every command module imports from the installed copy
    text = io.StringIO()
    with contextlib.redirect_stdout(text), contextlib.suppress(SystemExit):
        main([command, "--help"])
    assert f"usage: stiffflop {command}" in text.getvalue(), (command, text.getvalue())
text = io.StringIO()
with contextlib.redirect_stdout(text):
    assert main(["list"]) == 0
assert text.getvalue().startswith("tip "), text.getvalue()
"""


def test_installed_wheel_runs_from_any_directory(built: tuple[Path, Path], tmp_path: Path) -> None:
    _, wheel = built
    site = tmp_path / "site"
    _run([sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--target", str(site), str(wheel)],
         cwd=tmp_path)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    env = {**os.environ, "PYTHONPATH": str(site), "MUJOCO_GL": "egl"}
    _run([sys.executable, "-c", CHECK_INSTALLED, str(site)], cwd=elsewhere, env=env)
    stiffflop = [sys.executable, str(site / "bin" / "stiffflop")]  # the console script pip wrote
    out = elsewhere / "quick"
    quick = ["experiment", "tip", "--quick", "--no-video", "--workers", "1", "--out", str(out)]
    printed = _run([*stiffflop, *quick], cwd=elsewhere, env=env)
    assert "tip (kinematic" in printed
    assert (out / "returns.csv").is_file() and (out / "summary.json").is_file()
    assert not (ROOT / "stiffflop_mj" / "data").exists()
