"""experiments/midpoint_misses.py: each run's search mean and returned policy executed again, with where the
commanded, planned and executed mid-point pass the via-points."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest


def test_the_returned_and_the_searched_policy_are_scored_as_the_run_scored_them(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], experiment_script, no_figures
) -> None:
    from stiffflop_mj.experiments.runner import execute_experiment
    from stiffflop_mj.experiments.settings import build_settings

    out = tmp_path / "mid"
    execute_experiment(build_settings("midpoint", backend="kinematic", runs=1, iterations=5, workers=1,
                                      video=False, progress=False), out)  # fmt: skip
    capsys.readouterr()
    assert experiment_script("midpoint_misses").main([str(out)]) == 0
    line = capsys.readouterr().out.strip().splitlines()[-1]
    mean_part, returned_part = line.split(" | ")
    with np.load(out / "runs" / "run_000" / "result.npz") as r:
        final, before, via = float(r["final_return"]), r["finish_returns"][0], r["final_via_m"]
    assert float(returned_part.split("returned return ")[1].split(":")[0]) == pytest.approx(final, abs=0.005)
    assert float(mean_part.split("search mean return ")[1].split(":")[0]) == pytest.approx(before, abs=0.005)
    executed = [float(x) for x in returned_part.split("executed [")[1].split("]")[0].split(",")]
    np.testing.assert_allclose(executed, 1e3 * via, atol=0.005)
    # a folder of the paper's method (another policy layout) is refused with one line, not rebuilt wrongly
    config = json.loads((out / "config.json").read_text())
    (out / "config.json").write_text(json.dumps({**config, "method": "paper", "init": "demo"}))
    with pytest.raises(SystemExit) as err:
        experiment_script("midpoint_misses").main([str(out)])
    assert err.value.code == 2 and "--method paper --init demo" in capsys.readouterr().err


def test_a_folder_that_is_not_a_midpoint_experiment_is_refused(quick_tip: Path, experiment_script) -> None:
    with pytest.raises(SystemExit) as err:
        experiment_script("midpoint_misses").main([str(quick_tip)])
    assert err.value.code == 2
