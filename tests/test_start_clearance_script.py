"""experiments/start_clearance.py: the plain and the adapted start of moved tasks, side by side."""

from __future__ import annotations

import pytest


def test_a_clear_start_prints_the_same_for_both(capsys: pytest.CaptureFixture[str], experiment_script) -> None:
    """generalize_1's displaced demonstration keeps the body off the sphere at seed 0: the keep-out changes
    nothing, and both lines say so with the same figures."""
    assert experiment_script("start_clearance").main(["--tasks", "generalize_1"]) == 0
    plain, kept = capsys.readouterr().out.strip().splitlines()
    assert plain.startswith("generalize_1 plain: retargeted body ") and kept.startswith("generalize_1 keep-out: ")
    assert plain.split(": ", 1)[1] == kept.split(": ", 1)[1]
    assert float(plain.split("retargeted body ")[1].split(" mm")[0]) > 0.0


def test_an_unknown_task_is_refused(experiment_script) -> None:
    with pytest.raises(SystemExit) as err:
        experiment_script("start_clearance").main(["--tasks", "generalize_9"])
    assert err.value.code == 2
