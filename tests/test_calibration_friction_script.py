"""experiments/calibration_friction.py: dry friction warm-started on Load1, and the force pulses' after-effect."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from stiffflop_mj import data_path
from stiffflop_mj.calibration import read_recording
from stiffflop_mj.calibration.recordings import align_inputs


def test_a_missing_module_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str], experiment_script) -> None:
    script = experiment_script("calibration_friction")
    assert script.main(["--params", str(tmp_path / "none.json")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("calibration_friction: error:") and "none.json: no such file" in err and "\n" not in err


def test_the_measured_tip_moves_across_load1s_four_force_pulses(experiment_script) -> None:
    """The figures docs/calibration.md quotes for the measured tip: 0.24, 1.34, 1.68 and 0.31 mm."""
    script = experiment_script("calibration_friction")
    rec = align_inputs(read_recording(data_path("stiff-flop-module") / "Load1.mat"))[0]
    moves = script.pulse_moves_mm(rec, rec.tip_m)
    np.testing.assert_allclose(moves, [0.24, 1.34, 1.68, 0.31], atol=0.005)
    assert script.pulse_moves_mm(rec, np.repeat(rec.tip_m[:1], rec.samples, axis=0)) == [0.0] * 4
