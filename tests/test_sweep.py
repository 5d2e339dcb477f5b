"""Sweeps: the grid, identical results across executors and worker counts, resume, the CLI."""

import importlib.util
import json

import pytest

from stiffflop_mj.cli.main import main
from stiffflop_mj.experiments.sweep import execute_sweep, sweep_cells
from stiffflop_mj.transfer.demonstration import write_demo_csv
from stiffflop_mj.transfer.demonstrator import record_demonstration
from stiffflop_mj.transfer.task import default_task_path, load_task


@pytest.fixture(scope="module")
def demo_csv(tmp_path_factory):
    path = tmp_path_factory.mktemp("demo") / "demo.csv"
    write_demo_csv(record_demonstration(load_task(default_task_path("tip")), seed=1).demonstration, path)
    return path


def cells(demo_csv, workers=1, n_links=(2, 3)):
    return sweep_cells("tip", n_links=list(n_links), task_paths=[default_task_path("tip")], seeds=[0], runs=2,
                       iterations=4, backend="kinematic", workers=workers, demo_path=str(demo_csv))  # fmt: skip


def files(out, cell_names=("K2_tip_s0", "K3_tip_s0")):
    names = ["sweep.csv"] + [f"{c}/returns.csv" for c in cell_names]
    return {n: (out / n).read_bytes() for n in names}


def test_grid_names_and_arm_lengths(demo_csv, tmp_path, no_figures):
    grid = cells(demo_csv)
    assert [name for name, _ in grid] == ["K2_tip_s0", "K3_tip_s0"]
    rows = execute_sweep(grid, tmp_path, workers=1)
    assert [r["n_links"] for r in rows] == [2, 3]
    assert [round(r["arm_length_m"], 6) for r in rows] == [0.1, 0.15]  # one demonstration, two embodiments
    assert (tmp_path / "sweep.png").exists()
    summary = json.loads((tmp_path / "K2_tip_s0" / "summary.json").read_text())
    assert summary["runs"] == 2 and summary["iterations"] == 4
    # workers do not change the results; resume skips the finished cells and gives the same files
    other = tmp_path.parent / (tmp_path.name + "_w2")
    execute_sweep(cells(demo_csv, workers=2), other, workers=2)
    assert files(tmp_path) == files(other)
    execute_sweep(grid, tmp_path, workers=1, resume=True)
    assert files(tmp_path) == files(other)


@pytest.mark.skipif(importlib.util.find_spec("ray") is None, reason="Ray is not installed (extra 'distributed')")
def test_ray_executor_matches_local_byte_for_byte(demo_csv, tmp_path, no_figures):
    one = cells(demo_csv, n_links=(2,))  # one cell of two runs: the executors' equality, not the grid's
    execute_sweep(one, tmp_path / "local", workers=2)
    execute_sweep(one, tmp_path / "ray", workers=2, executor="ray")  # a local Ray with 2 CPUs
    assert files(tmp_path / "local", ("K2_tip_s0",)) == files(tmp_path / "ray", ("K2_tip_s0",))


def test_cli_errors(tmp_path):
    assert main(["sweep", "--n-links", "0", "--out", str(tmp_path / "o")]) == 2
    assert main(["sweep", "--runs", "0", "--out", str(tmp_path / "o")]) == 2
    assert main(["sweep", "--seeds", "0", "-1", "--out", str(tmp_path / "o")]) == 2
    assert not (tmp_path / "o").exists()


def test_repeated_values_are_merged_and_every_option_reaches_the_cells(demo_csv):
    grid = sweep_cells("tip", n_links=[2, 2, 3], task_paths=[default_task_path("tip")] * 2, seeds=[0, 0],
                       runs=1, iterations=2, backend="kinematic", workers=1, demo_path=str(demo_csv),
                       credit="episode", floor="fixed", policy_space="q", floor_shape="isotropic")  # fmt: skip
    assert [name for name, _ in grid] == ["K2_tip_s0", "K3_tip_s0"]
    for _, s in grid:
        r = s.refinement()
        assert (r.credit, r.floor, r.policy_space, r.floor_shape) == ("episode", "fixed", "q", "isotropic")


def test_a_refused_sweep_leaves_nothing_behind(demo_csv, tmp_path, capsys):
    out = tmp_path / "sweep"
    assert main(["sweep", "--n-links", "3", "1", "--out", str(out)]) == 2  # K = 1 cannot reach the tip task
    err = capsys.readouterr().err.strip()
    assert err.startswith("stiffflop sweep: error: sweep cell K1_tip_s0: ") and "beyond the tip's reach" in err
    assert len(err.splitlines()) == 1 and not out.exists()
    assert main(["sweep", "--n-links", "2", "11", "--out", str(out)]) == 2
    assert "--n-links 11: at most 10 segments" in capsys.readouterr().err and not out.exists()
    out.mkdir()
    (out / "notes.txt").write_text("mine\n")
    with pytest.raises(ValueError, match="notes.txt, which is not part of this sweep"):
        execute_sweep(cells(demo_csv), out, workers=1)
    assert [p.name for p in out.iterdir()] == ["notes.txt"]
