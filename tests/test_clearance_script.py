"""experiments/clearance.py: the per-run via-point distances and body clearances it prints."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from stiffflop_mj.transfer.task import default_task_path, load_task


def _clearance_by_sampling(points: np.ndarray, center: np.ndarray, radius: float, body_radius: float) -> float:
    """Oracle: the body's surface to the sphere's [m], the polyline (P, 3) sampled densely."""
    s = np.linspace(0.0, 1.0, 4001)[:, None]
    dense = np.concatenate([a + s * (b - a) for a, b in zip(points[:-1], points[1:], strict=True)])
    return float(np.linalg.norm(dense - center, axis=1).min() - radius - body_radius)


def test_clearance_at_the_first_via_point_and_success(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], experiment_script
) -> None:
    task = load_task(default_task_path("tip"))
    c, r = task.sphere_center_m, task.sphere_radius_m
    v1, v2 = task.via_points_m
    body_radius = 0.016  # the experiments' arm
    T = 6
    rest = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.05], [0.0, 0.0, 0.10], [0.0, 0.0, 0.15]])
    body = np.tile(rest, (2, T, 1, 1))  # (runs, T, P = 4, 3): straight up, far from the sphere
    # run 0: tip on v1 at step 1 with the body swung wide of the sphere, on v2 at step 4
    body[0, 1] = [[0.0, 0.0, 0.0], [0.03, -0.02, 0.03], [0.06, -0.02, 0.05], v1]
    body[0, 4, 3] = v2
    # run 1: tip 20 mm above v1 at step 2 with a body point 1 mm off the sphere, on v2 at step 4
    body[1, 2] = [[0.0, 0.0, 0.0], [0.0, 0.0, 0.05], c + [0.0, 0.0, r + body_radius + 0.001], v1 + [0.0, 0.0, 0.020]]
    body[1, 4, 3] = v2
    np.savez(tmp_path / "arrays.npz", final_body=body, runs=np.arange(2))
    config = {"tasks": {"tip": task.to_dict()}, "n_links": 3, "rest_length_m": 0.05}
    (tmp_path / "config.json").write_text(json.dumps(config))
    assert experiment_script("clearance").main([str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "tolerance 3.0 mm" in out
    lines = [line.split() for line in out.splitlines() if line[:4].strip() in ("0", "1")]
    clear0 = 1e3 * _clearance_by_sampling(body[0, 1], c, r, body_radius)
    clear1 = 1e3 * _clearance_by_sampling(body[1, 2], c, r, body_radius)
    assert clear0 > 10.0 and clear1 < 1.0  # the geometry means what the comments say
    assert lines[0][:5] == ["0", "0.0", "(", "1),", "0.0"] and lines[0][-2:] == ["1.00", "yes"]
    assert float(lines[0][-5]) == pytest.approx(clear0, abs=0.06) and lines[0][-3] == lines[0][-5]
    assert lines[1][1] == "20.0" and lines[1][-1] == "no"
    assert float(lines[1][-5]) == pytest.approx(clear1, abs=0.06) and lines[1][-2] == "0.67"
    assert f"runs that succeed: 1, clearance at via-point 1 median {clear0:.1f} mm" in out
    assert f"runs that miss via-point 1 by > 10 mm: 1, clearance at via-point 1 median {clear1:.1f} mm" in out


def test_the_mid_point_experiment_is_judged_at_its_mid_point(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], experiment_script
) -> None:
    task = load_task(default_task_path("tip"))
    v1, v2 = task.via_points_m
    T, P = 6, 7  # P = 7 body points: s = 0, 0.5, ..., 3; the mid-point s = 1.5 is point 3
    body = np.tile(np.linspace([0.0, 0.0, 0.0], [0.0, 0.0, 0.15], P), (1, T, 1, 1))
    body[0, 1, 3], body[0, 4, 3] = v1, v2  # the mid-point passes both via-points; the tip stays far
    np.savez(tmp_path / "arrays.npz", final_body=body, runs=np.arange(1))
    config = {"tasks": {"midpoint": task.to_dict()}, "n_links": 3, "rest_length_m": 0.05,
              "refinement": {"point_s": 1.5, "n_per_link": 2}}
    (tmp_path / "config.json").write_text(json.dumps(config))
    assert experiment_script("clearance").main([str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "via-points judged at the backbone point s = 1.5" in out
    row = next(line.split() for line in out.splitlines() if line[:4].strip() == "0")
    assert row[:3] == ["0", "0.0", "("] and row[-1] == "yes"
    # a controlled point off the body's sampling grid is refused in one line
    config["refinement"] = {"point_s": 1.25, "n_per_link": 2}
    (tmp_path / "config.json").write_text(json.dumps(config))
    with pytest.raises(SystemExit) as err:
        experiment_script("clearance").main([str(tmp_path)])
    assert err.value.code == 2 and "point_s 1.25 is not a point" in capsys.readouterr().err
    # the same folder read as a tip experiment: the tip passes neither via-point
    config.pop("refinement")
    (tmp_path / "config.json").write_text(json.dumps(config))
    experiment_script("clearance").main([str(tmp_path)])
    row = next(line.split() for line in capsys.readouterr().out.splitlines() if line[:4].strip() == "0")
    assert float(row[1]) > 10.0 and row[-1] == "no"


def test_a_folder_without_arrays_is_refused(tmp_path: Path, experiment_script) -> None:
    with pytest.raises(SystemExit) as err:
        experiment_script("clearance").main([str(tmp_path)])
    assert err.value.code == 2
