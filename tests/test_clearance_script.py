"""experiments/clearance.py: the per-run via-point distances and body clearances it prints."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from stiffflop_mj.transfer.task import default_task_path, load_task


def test_clearance_at_the_first_via_point_and_success(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], experiment_script
) -> None:
    task = load_task(default_task_path("tip"))
    c, r = task.sphere_center_m, task.sphere_radius_m
    v1, v2 = task.via_points_m
    T = 6
    body = np.zeros((2, T, 3, 3))
    body[:, :, 2] = [0.0, 0.0, 0.15]  # the tip at rest, far from everything
    # run 0: tip on v1 at step 1 (body point 12 mm off the sphere's surface), on v2 at step 4
    body[0, 1, 2], body[0, 1, 1] = v1, c + [r + 0.012, 0.0, 0.0]
    body[0, 4, 2] = v2
    body[0, :, 1] = np.where(np.arange(T)[:, None] == 1, body[0, :, 1], [0.0, 0.0, 0.05])
    # run 1: tip 20 mm from v1 at step 2 with a body point 1 mm off the surface, on v2 at step 4
    body[1, 2, 2], body[1, 2, 1] = v1 + [0.0, 0.0, 0.020], c + [0.0, 0.0, r + 0.001]
    body[1, 4, 2] = v2
    body[1, :, 1] = np.where(np.arange(T)[:, None] == 2, body[1, :, 1], [0.0, 0.0, 0.05])
    np.savez(tmp_path / "arrays.npz", final_body=body, runs=np.arange(2))
    config = {"tasks": {"tip": task.to_dict()}, "n_links": 3, "rest_length_m": 0.05}
    (tmp_path / "config.json").write_text(json.dumps(config))
    assert experiment_script("clearance").main([str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "tolerance 3.0 mm" in out
    lines = [line.split() for line in out.splitlines() if line[:4].strip() in ("0", "1")]
    assert lines[0][:5] == ["0", "0.0", "(", "1),", "0.0"] and lines[0][-5:-2] == ["12.0", "/", "12.0"]
    assert lines[0][-2:] == ["0.50", "yes"]  # the middle of the three body points is nearest the sphere
    assert lines[1][1] == "20.0" and lines[1][-5:] == ["1.0", "/", "1.0", "0.50", "no"]
    assert "runs that succeed: 1, clearance at via-point 1 median 12.0 mm" in out
    assert "runs that miss via-point 1 by > 10 mm: 1, clearance at via-point 1 median 1.0 mm" in out
    assert "body point nearest the sphere then at s/K 0.50-0.50" in out


def test_a_folder_without_arrays_is_refused(tmp_path: Path, experiment_script) -> None:
    with pytest.raises(SystemExit) as err:
        experiment_script("clearance").main([str(tmp_path)])
    assert err.value.code == 2
