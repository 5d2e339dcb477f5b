"""experiments/calibration_masses.py: the NoLoad fit with the masses of TMTDyn's model held."""

from __future__ import annotations

import re
from pathlib import Path

import pytest


def test_a_missing_recording_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str], experiment_script) -> None:
    script = experiment_script("calibration_masses")
    assert script.main(["--fit", str(tmp_path / "none.mat")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("calibration_masses: error:") and "none.mat: no such file" in err and "\n" not in err
    assert script.section_mass_kg(0.044) == pytest.approx(0.02478, abs=5e-5)  # 24.78 g, as TMTDyn's model


@pytest.mark.slow
def test_the_fit_holds_the_masses_and_scores_both_recordings(capsys: pytest.CaptureFixture[str],
                                                             experiment_script) -> None:
    assert experiment_script("calibration_masses").main(["--max-evals", "1", "--gravity", "axis"]) == 0
    out = capsys.readouterr().out
    assert "masses held: section 24.78 g, sensor and mount 13.47 g; gravity axis (0.0, 0.0, 1.0)" in out
    scores = re.findall(r"scored on (\w+)\.mat: tip error mean ([\d.]+) %", out)
    assert [name for name, _ in scores] == ["NoLoad", "Load1"]
    assert all(0.0 < float(v) < 100.0 for _, v in scores)
