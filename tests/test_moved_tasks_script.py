"""experiments/moved_tasks.py: variants drawn as stated and judged by the experiment's own checks."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

from stiffflop_mj.transfer.task import default_task_path, load_task


def test_tip_variants_move_each_via_point_within_the_range_and_keep_the_via_point_rule(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], experiment_script
) -> None:
    base = load_task(default_task_path("tip"))
    out = tmp_path / "v"
    args = ["--task", str(default_task_path("tip")), "--n", "4", "--move-mm", "17", "51", "--out", str(out)]
    assert experiment_script("moved_tasks").main(args) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    files = sorted(out.glob("mv_*.json"))
    assert lines[0] == "tip.json (the task itself): accepted"
    assert len(files) == 4 and len(lines) == 6 and re.fullmatch(r"\d of 4 variants accepted, 0 of them .*", lines[-1])
    for path in files:
        task = load_task(path)
        moved = np.linalg.norm(task.via_points_m - base.via_points_m, axis=1)
        assert np.all((moved >= 0.017 - 1e-4) & (moved <= 0.051 + 1e-4)), moved  # rounded to 0.1 mm
        gap = np.linalg.norm(task.via_points_m - task.sphere_center_m, axis=1) - task.sphere_radius_m
        assert np.all(gap >= 0.019 - 1e-4), gap  # the body's 16 mm and the 3 mm tolerance
        line = next(x for x in lines if x.startswith(path.stem + ":"))
        assert line.endswith(": accepted") or ": refused: " in line
        assert json.loads(path.read_text())["sphere"] == json.loads(default_task_path("tip").read_text())["sphere"]


def test_midpoint_variant_is_judged_by_the_reach_check_and_bad_options_are_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], experiment_script
) -> None:
    """A mid-point variant prints the reach the experiment checks and its verdict follows the tolerance."""
    script = experiment_script("moved_tasks")
    assert script.main(["--n", "1", "--out", str(tmp_path)]) == 0
    first, line = capsys.readouterr().out.strip().splitlines()[:2]
    # the shipped task itself: accepted, its start chosen among the subsets of its via-points
    assert first.startswith("midpoint.json (the task itself), reach [") and first.endswith(": accepted")
    assert re.search(r"start (moved onto )?(via1\+via2|via1|via2|none) via \[", first), first
    reach = [float(x) for x in re.search(r"reach \[([^\]]+)\] mm", line).group(1).split(",")]
    assert (": accepted" in line) == (max(reach) <= 3.0)
    assert ("; warning: via_points[" in line) <= (": accepted" in line)  # a warning only on an accepted task
    if max(reach) > 3.0:  # the refusal names the first via-point beyond the tolerance
        assert f"no closer than {next(d for d in reach if d > 3.0):.1f} mm" in line
    for bad in (["--move-mm", "5", "2"], ["--n", "0"], ["--task", str(tmp_path / "none.json")]):
        with pytest.raises(SystemExit):
            script.main(bad + ["--out", str(tmp_path)])
    capsys.readouterr()


def test_a_task_the_experiment_refuses_is_refused_in_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], experiment_script
) -> None:
    """A task whose own via-point breaks the via-point rule is refused before any variant is drawn."""
    task = json.loads(default_task_path("tip").read_text())
    c = np.array(task["sphere"]["center"])
    task["via_points"][0] = (c + [0.0, 0.0, task["sphere"]["radius"] + 0.005]).tolist()  # 5 mm off its surface
    (tmp_path / "t.json").write_text(json.dumps(task))
    with pytest.raises(SystemExit) as exc:
        experiment_script("moved_tasks").main(["--task", str(tmp_path / "t.json"), "--out", str(tmp_path / "o")])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert "via_points[0]" in err[-1] and "5.0 mm from the sphere's surface" in err[-1]
    assert not (tmp_path / "o").exists()


def test_the_paper_start_is_evaluated_when_the_start_search_did_not_try_it(experiment_script) -> None:
    """The warning's reference is the paper's start on the arm alone: the start search's "none" candidate,
    or, where a search over many via-points did not try it, the paper's start evaluated the same way (the
    same figures on the shipped task, its candidate removed)."""
    import dataclasses

    from stiffflop_mj.experiments.plan import load_demonstration
    from stiffflop_mj.experiments.points import MidpointControl
    from stiffflop_mj.experiments.settings import build_settings
    from stiffflop_mj.transfer.backends import PhysicsBackend
    from stiffflop_mj.transfer.midpoint import prepare_midpoint

    script = experiment_script("moved_tasks")
    path = default_task_path("midpoint")
    settings = build_settings("midpoint", task_paths=(str(path),))
    task, arm, config = load_task(path), settings.arm(), settings.refinement()
    backend = PhysicsBackend(arm, duration_s=task.duration_s)
    prep, tip, q_ref = prepare_midpoint(arm, task, load_demonstration(settings, settings.demo_task), config,
                                        adapt=True, backend=backend)  # fmt: skip
    control = MidpointControl(tip, q_ref)
    tried = script.paper_start(prep, task, backend, config, control)
    assert tried is prep.start_candidates["none"]
    again = script.paper_start(dataclasses.replace(prep, start_candidates={}), task, backend, config, control)
    assert again.ret == pytest.approx(tried.ret, abs=1e-9)
    assert again.via_point_distance_m == pytest.approx(tried.via_point_distance_m, abs=1e-9)
