"""experiments/final_choice.py: it executes each run's search mean and best trial again, as the run scored
them, and counts what either final choice gives."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest


def test_both_choices_are_executed_and_the_default_returns_the_higher(
    quick_tip: Path, capsys: pytest.CaptureFixture[str], experiment_script
) -> None:
    capsys.readouterr()
    assert experiment_script("final_choice").main([str(quick_tip)]) == 0
    out = capsys.readouterr().out
    lines = [line for line in out.splitlines() if line.startswith("run_")]
    assert len(lines) == 3
    for line in lines:
        mean = float(line.split("search mean ")[1].split(",")[0])
        best = float(line.split("best trial #")[1].split(" ")[1].rstrip(","))
        with np.load(quick_tip / "runs" / line[:7] / "checkpoint.npz") as c:
            trial = int(line.split("best trial #")[1].split(" ")[0])
            assert trial == int(np.argmax(c["opt_returns"]))
            assert best == pytest.approx(c["opt_returns"][trial], abs=0.005)
        with np.load(quick_tip / "runs" / line[:7] / "result.npz") as r:
            final = float(r["final_return"])  # the tip experiment's default: --final best
        assert round(final, 2) == max(mean, best)
    summary = out.strip().splitlines()[-1]
    assert summary.startswith("tip (kinematic, 3 runs): success with the search mean (--final mean) ")


def test_bad_input_is_refused(tmp_path: Path, experiment_script) -> None:
    with pytest.raises(SystemExit) as err:
        experiment_script("final_choice").main([str(tmp_path)])
    assert err.value.code == 2
