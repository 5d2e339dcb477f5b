"""experiments/start_fit.py: the adapted start's stages, each scored on the model, as commanded and measured."""

import re

import numpy as np
import pytest

from stiffflop_mj.transfer.task import default_task_path

_NUM = r"(-?\d+\.\d)"
_PART = rf"via \[\s*{_NUM},\s*{_NUM}\] clear\s+{_NUM}"


def _stages(out: str) -> dict[str, np.ndarray]:
    """{stage: (3, 3) rows analytic / commanded / measured of [via1, via2, clearance] mm}."""
    stages = {}
    for line in out.splitlines():
        m = re.match(rf"\s+(.+?)\s+analytic {_PART} \| commanded {_PART} \| measured {_PART}$", line)
        if m:
            stages[m.group(1)] = np.array([float(x) for x in m.groups()[1:]]).reshape(3, 3)
    return stages


def test_stages_on_the_analytic_model(experiment_script, capsys):
    """On the kinematic backend the commanded and measured motions are the analytic ones; the displaced
    demonstration passes the via-points; keeping it off the sphere leaves the body clear; the policy
    fitted with the components asked is reported with its BIC."""
    assert experiment_script("start_fit").main(["--task", str(default_task_path("generalize_3")), "--backend",
                                                "kinematic", "--components", "2"]) == 0  # fmt: skip
    stages = _stages(capsys.readouterr().out)
    assert list(stages)[:3] == ["displaced", "held off", "in range"]  # the kinematic arm has no range to leave
    assert list(stages)[3].startswith("policy (K=") and re.match(r"K=2 bic -?\d+", list(stages)[4])
    for rows in stages.values():
        np.testing.assert_allclose(rows[1], rows[0], atol=0.1)
        np.testing.assert_allclose(rows[2], rows[0], atol=0.1)
    assert stages["displaced"][0, :2] == pytest.approx([0.0, 0.0], abs=0.2)
    assert stages["displaced"][0, 2] < 0.0 < stages["held off"][0, 2]


def test_bad_input_is_refused(experiment_script, capsys):
    with pytest.raises(SystemExit):
        experiment_script("start_fit").main(["--components", "0"])
    assert "--components: values must be >= 1" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        experiment_script("start_fit").main(["--task", "/nonexistent.json"])
    assert "nonexistent.json" in capsys.readouterr().err
