"""Checkpoints and run results record their run and configuration; a bad file gets one line naming it."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from stiffflop_mj.cli.main import main
from stiffflop_mj.experiments.checkpoints import RunIdentity, load_checkpoint, save_checkpoint
from stiffflop_mj.transfer.demonstration import write_demo_csv
from stiffflop_mj.transfer.demonstrator import record_demonstration
from stiffflop_mj.transfer.refinement import RunState
from stiffflop_mj.transfer.task import default_task_path, load_task

ME = RunIdentity(run=0, seed=11, config_hash="a" * 64)


def _state() -> RunState:
    return RunState(optimizer={"mean": np.arange(3.0), "n_told": 4, "rule": "success"}, returns=[1.0, 2.0],
                    snapshot_iters=[1], snapshot_rewards=[np.ones((2, 2))])  # fmt: skip


def _refused(path: Path, identity: RunIdentity = ME) -> str:
    with pytest.raises(ValueError) as err:
        load_checkpoint(path, identity)
    text = str(err.value)
    assert text.startswith(f"{path}: ") and "\n" not in text
    return text


def test_a_checkpoint_round_trips_with_its_identity(tmp_path: Path) -> None:
    path = tmp_path / "checkpoint.npz"
    save_checkpoint(path, ME, _state(), 1.5, 2.5)
    state, sim_s, total_s = load_checkpoint(path, ME)
    assert (sim_s, total_s) == (1.5, 2.5) and state.returns == [1.0, 2.0] and state.iteration == 2
    assert state.optimizer["n_told"] == 4 and state.optimizer["rule"] == "success"
    np.testing.assert_array_equal(state.optimizer["mean"], np.arange(3.0))


def test_truncated_garbage_and_foreign_checkpoints_are_refused(tmp_path: Path) -> None:
    good = tmp_path / "good.npz"
    save_checkpoint(good, ME, _state(), 0.0, 0.0)
    cut = tmp_path / "cut.npz"
    cut.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    assert "not a readable checkpoint (truncated or damaged)" in _refused(cut)
    garbage = tmp_path / "garbage.npz"
    garbage.write_bytes(b"\x00garbage, not an archive" * 10)
    assert "not a readable checkpoint (not an npz archive)" in _refused(garbage)
    anonymous = tmp_path / "anonymous.npz"
    np.savez(anonymous, returns=np.zeros(2))
    assert "records no run identity" in _refused(anonymous)
    other = RunIdentity(run=1, seed=12, config_hash=ME.config_hash)
    assert "the checkpoint of run 0 (seed 11), found in the folder of run 1 (seed 12)" in _refused(good, other)
    assert "a checkpoint of another configuration" in _refused(good, RunIdentity(0, 11, "b" * 64))


def test_a_swapped_checkpoint_stops_the_resume_with_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], no_figures: None
) -> None:
    demo = tmp_path / "demo.csv"
    write_demo_csv(record_demonstration(load_task(default_task_path("tip")), seed=3).demonstration, demo)
    out = tmp_path / "o"
    argv = ["experiment", "tip", "--backend", "kinematic", "--runs", "2", "--iterations", "3", "--workers", "1",
            "--no-video", "--no-progress", "--demo", str(demo), "--out", str(out)]  # fmt: skip
    assert main(argv) == 0
    runs = out / "runs"
    for r in ("run_000", "run_001"):
        (runs / r / "result.npz").unlink()
    shutil.copy(runs / "run_001" / "checkpoint.npz", runs / "run_000" / "checkpoint.npz")
    capsys.readouterr()
    assert main([*argv, "--resume"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"stiffflop experiment: error: {runs / 'run_000' / 'checkpoint.npz'}: the checkpoint of "
                          "run 1 (seed ") and len(err.splitlines()) == 1  # fmt: skip
    (runs / "run_000" / "checkpoint.npz").write_bytes(b"PK\x03\x04 truncated")
    assert main([*argv, "--resume"]) == 2
    assert "checkpoint.npz: not a readable checkpoint" in capsys.readouterr().err


def test_a_run_result_round_trips_its_finish_and_one_from_before_the_finish_loads(tmp_path: Path) -> None:
    from stiffflop_mj.experiments.checkpoints import load_result, save_result
    from stiffflop_mj.experiments.results import RunRecord
    from stiffflop_mj.transfer.objectives import Evaluation

    ev = Evaluation(point_path=np.zeros((4, 3)), rewards=np.ones((4, 2)), ret=7.5,
                    via_point_distance_m=np.array([1e-3]), irrelevant_distance_m=np.zeros(0), violation_steps=0)
    record = RunRecord(run=0, seed=11, returns=np.arange(3.0), final_theta=np.ones(4), final=ev,
                       final_q=np.zeros((4, 3)), final_body=np.zeros((4, 2, 3)), policy_priors=np.ones(1),
                       policy_means=np.zeros((1, 4)), policy_covariances=np.eye(4)[None],
                       snapshot_iters=np.zeros(0, dtype=int), snapshot_rewards=np.zeros((0, 4, 2)),
                       time_s=np.array([1.0, 2.0]), finish_returns=np.array([7.0, 7.5, 7.2]),
                       finish_misses_m=np.array([3e-3, 1e-3, 2e-3]))  # fmt: skip
    save_result(tmp_path / "result.npz", ME, record)
    back = load_result(tmp_path / "result.npz", ME)
    np.testing.assert_array_equal(back.finish_returns, [7.0, 7.5, 7.2])
    np.testing.assert_array_equal(back.finish_misses_m, [3e-3, 1e-3, 2e-3])
    assert back.final_return == 7.5
    data = dict(np.load(tmp_path / "result.npz"))
    del data["finish_misses_m"]  # a run finished before the finish kept its misses
    np.savez(tmp_path / "older.npz", **data)
    assert load_result(tmp_path / "older.npz", ME).finish_misses_m.size == 0
    del data["finish_returns"]  # a run finished before the finish existed
    np.savez(tmp_path / "old.npz", **data)
    assert load_result(tmp_path / "old.npz", ME).finish_returns.size == 0
