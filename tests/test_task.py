"""Task geometry files: loading, validation messages, round trip."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from stiffflop_mj.transfer.task import Task, default_task_path, load_task, save_task

GOOD = {
    "via_points": [[0.05, 0.03, 0.13], [-0.02, 0.07, 0.14]],
    "irrelevant": [[-0.06, -0.06, 0.10]],
    "sphere": {"center": [0.04, 0.07, 0.09], "radius": 0.025},
    "alpha": 100.0,
    "duration_s": 4.0,
    "steps": 100,
}


def _write(tmp_path: Path, data: object, name: str = "task.json") -> Path:
    path = tmp_path / name
    path.write_text(data if isinstance(data, str) else json.dumps(data))
    return path


def _with(**changes: object) -> dict:
    data = json.loads(json.dumps(GOOD))
    for key, value in changes.items():
        if value is None:
            del data[key]
        else:
            data[key] = value
    return data


def test_default_task_loads_with_documented_schema() -> None:
    path = default_task_path("tip")
    assert path.name == "tip.json" and path.parent.name == "tasks" and path.exists()
    task = load_task(path)
    raw = json.loads(path.read_text())
    np.testing.assert_array_equal(task.via_points_m, raw["via_points"])
    np.testing.assert_array_equal(task.irrelevant_m, raw["irrelevant"])
    np.testing.assert_array_equal(task.sphere_center_m, raw["sphere"]["center"])
    assert task.sphere_radius_m == raw["sphere"]["radius"]
    assert task.alpha_per_m == raw["alpha"] and task.duration_s == raw["duration_s"]
    assert task.steps == raw["steps"] and task.cut_m is None
    assert task.to_dict() == {k: raw[k] for k in task.to_dict()}


def test_times_and_candidates() -> None:
    task = Task.from_dict(GOOD)
    t = task.times_s
    assert t.shape == (100,) and t[0] == 0.0 and t[-1] == pytest.approx(4.0)
    np.testing.assert_allclose(np.diff(t), 4.0 / 99)
    assert task.candidates_m.shape == (3, 3)
    np.testing.assert_array_equal(task.candidates_m[2], GOOD["irrelevant"][0])


@pytest.mark.parametrize("seed", range(3))
def test_generated_tasks_round_trip(tmp_path: Path, seed: int) -> None:
    rng = np.random.default_rng(seed)
    n_via, n_irr = int(rng.integers(1, 4)), int(rng.integers(0, 3))
    data = {
        "via_points": rng.uniform(-0.1, 0.15, (n_via, 3)).tolist(),
        "irrelevant": rng.uniform(-0.1, 0.15, (n_irr, 3)).tolist(),
        "sphere": {"center": rng.uniform(-0.1, 0.1, 3).tolist(), "radius": float(rng.uniform(0.005, 0.05))},
        "alpha": float(rng.uniform(10, 300)),
        "duration_s": float(rng.uniform(1, 10)),
        "steps": int(rng.integers(2, 500)),
        "cut": rng.uniform(-0.1, 0.1, (int(rng.integers(2, 5)), 3)).tolist(),
    }
    task = load_task(_write(tmp_path, data))
    assert task.via_points_m.shape == (n_via, 3) and task.irrelevant_m.shape == (n_irr, 3)
    assert task.to_dict() == data
    save_task(task, tmp_path / "again.json")
    assert load_task(tmp_path / "again.json").to_dict() == data


def test_arrays_are_read_only() -> None:
    task = Task.from_dict(GOOD)
    with pytest.raises(ValueError):
        task.via_points_m[0, 0] = 1.0


def test_free_text_keys_are_ignored(tmp_path: Path) -> None:
    task = load_task(_write(tmp_path, _with(description="tip task", _comment="x")))
    assert "description" not in task.to_dict()


@pytest.mark.parametrize(
    ("data", "message"),
    [
        (_with(alpha=None), "missing key(s): alpha"),
        (_with(via_points=None, steps=None), "missing key(s): via_points, steps"),
        (_with(via_points=[[0.05, 0.03]]), "via_points[0]: expected 3 coordinates [x, y, z], got 2"),
        (_with(via_points=[[0, 0, 0.1], [0, 0, 0.1, 0]]), "via_points[1]: expected 3 coordinates"),
        (_with(via_points=[]), "via_points: expected at least 1 point(s), got 0"),
        (_with(via_points=[0.1, 0.2, 0.3]), "via_points[0]: expected [x, y, z], got 0.1"),
        (_with(irrelevant=[[0, "a", 0]]), "irrelevant[0][1]: expected a number, got 'a'"),
        (_with(sphere={"center": [0, 0, 0.1], "radius": -0.01}), "sphere.radius: must be > 0 m, got -0.01"),
        (_with(sphere={"center": [0, 0, 0.1]}), "sphere: missing key 'radius'"),
        (_with(sphere={"center": [0, 0], "radius": 0.01}), "sphere.center: expected 3 coordinates"),
        (_with(sphere=[0, 0, 0.1]), "sphere: expected an object with 'center' and 'radius'"),
        (_with(alpha=0), "alpha: must be > 0"),
        (_with(alpha=True), "alpha: expected a number, got True"),
        (_with(duration_s=-1.0), "duration_s: must be > 0 s, got -1.0"),
        (_with(steps=1), "steps: must be >= 2, got 1"),
        (_with(steps=10.5), "steps: expected an integer, got 10.5"),
        (_with(steps="100"), "steps: expected an integer, got '100'"),
        (_with(cut=[[0, 0, 0.1]]), "cut: expected at least 2 point(s), got 1"),
        (_with(cut=[[0, 0, 0.1], [0, 0, 0.1]]), "cut: consecutive points must differ"),
        (_with(alpha=10**400), "alpha: must be finite, got an integer of 401 digits"),
        (_with(viapoints=[[0, 0, 0]]), "unknown key(s): viapoints"),
        (_with(via_points=[[0.05, 1e12, 0.13]]), "via_points[0][1]: 1e+12 m is beyond any plausible arm "
                                                  "(|value| <= 10 m; task lengths are metres)"),
        (_with(irrelevant=[[-60.0, -60.0, 100.0]]), "irrelevant[0][0]: -60 m is beyond any plausible arm"),
        (_with(irrelevant=[[0.05, 0.03, 0.13]]), "irrelevant[0] [0.05, 0.03, 0.13] is the same point as via_points[0]"),
        (_with(cut=[[0, 0, 0.1], [0, 0, 150]]), "cut[1][2]: 150 m is beyond any plausible arm"),
        (_with(sphere={"center": [0, 0, 0.1], "radius": 25}), "sphere.radius: 25 m is beyond any plausible arm"),
        (_with(sphere={"center": [0, -10.01, 0.1], "radius": 0.01}), "sphere.center[1]: -10.01 m is beyond"),
        ([GOOD], "expected a JSON object at the top level, got list"),
    ],
)
def test_malformed_task_files_name_the_field(tmp_path: Path, data: object, message: str) -> None:
    path = _write(tmp_path, data)
    with pytest.raises(ValueError) as err:
        load_task(path)
    assert str(err.value).startswith(f"{path}: ")
    assert message in str(err.value)


def test_nan_and_infinity_are_refused(tmp_path: Path) -> None:
    text = json.dumps(GOOD).replace("0.025", "NaN")
    with pytest.raises(ValueError, match=r"sphere\.radius: must be finite, got nan"):
        load_task(_write(tmp_path, text))
    text = json.dumps(GOOD).replace("0.13", "Infinity")
    with pytest.raises(ValueError, match=r"via_points\[0\]\[2\]: must be finite, got inf"):
        load_task(_write(tmp_path, text))


def test_not_json_and_missing_file(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="not valid JSON"):
        load_task(_write(tmp_path, "{via_points: 1"))
    with pytest.raises(FileNotFoundError, match="task file not found"):
        load_task(tmp_path / "nope.json")


def test_ten_metres_is_the_largest_coordinate(tmp_path: Path) -> None:
    task = load_task(_write(tmp_path, _with(irrelevant=[[10.0, -10.0, 0.1]])))
    np.testing.assert_array_equal(task.irrelevant_m, [[10.0, -10.0, 0.1]])
    with pytest.raises(ValueError, match=r"via_points\[0\]\[2\]: 11 m is beyond any plausible arm"):
        Task(via_points_m=[[0, 0, 11.0]], irrelevant_m=[], sphere_center_m=[0, 0, 0], sphere_radius_m=0.01,
             alpha_per_m=1.0, duration_s=1.0, steps=10)


def test_direct_construction_validates() -> None:
    with pytest.raises(ValueError, match="sphere.radius: must be > 0"):
        Task(via_points_m=[[0, 0, 0.1]], irrelevant_m=[], sphere_center_m=[0, 0, 0], sphere_radius_m=0.0,
             alpha_per_m=1.0, duration_s=1.0, steps=10)
    task = Task(via_points_m=[[0, 0, 0.1]], irrelevant_m=[], sphere_center_m=[0, 0, 0], sphere_radius_m=0.01,
                alpha_per_m=1.0, duration_s=1.0, steps=10)
    assert task.irrelevant_m.shape == (0, 3)


def test_a_via_point_inside_the_sphere_is_refused(tmp_path: Path) -> None:
    center = GOOD["sphere"]["center"]
    inside = [center[0] + 0.02, center[1], center[2]]  # 0.02 m from the center, radius 0.025 m
    with pytest.raises(ValueError, match=r"via_points\[1\] .* inside the proscribed sphere"):
        load_task(_write(tmp_path, _with(via_points=[GOOD["via_points"][0], inside])))
    on_surface = [center[0] + 0.025, center[1], center[2]]  # touching it is allowed, as is an irrelevant inside
    task = load_task(_write(tmp_path, _with(via_points=[on_surface], irrelevant=[inside]), "ok.json"))
    assert task.via_points_m.shape == (1, 3)


def test_check_reach_names_the_point_beyond_the_reach() -> None:
    task = Task.from_dict({**GOOD, "cut": [[0.0, 0.0, 0.15], [0.0, 0.0, 0.25]]})
    distances = np.linalg.norm(task.via_points_m, axis=1)  # 0.145 and 0.158 m
    task.check_reach(0.25, float(distances.max()))  # every point exactly within: accepted
    with pytest.raises(ValueError, match=r"via_points\[1\] .* 0\.158 m .* beyond the mid-point's reach of 0\.150 m"):
        task.check_reach(0.27, 0.15, point="mid-point")
    Task.from_dict({**GOOD, "via_points": [[0.0, 0.0, 0.1]]}).check_reach(0.12)  # the irrelevant one at 0.131 m
    with pytest.raises(ValueError, match=r"cut\[1\] .* 0\.250 m .* beyond the tip's reach of 0\.240 m"):
        task.check_reach(0.24, 0.2)


def test_default_task_path_rejects_paths() -> None:
    assert default_task_path("tip.json") == default_task_path("tip")
    with pytest.raises(ValueError, match="name: expected a bare task name"):
        default_task_path("../tip")


def test_irrelevant_candidates_are_points_or_none_at_all() -> None:
    t = load_task(default_task_path("tip"))
    kw = dict(via_points_m=t.via_points_m, sphere_center_m=t.sphere_center_m, sphere_radius_m=t.sphere_radius_m,
              alpha_per_m=t.alpha_per_m, duration_s=t.duration_s, steps=t.steps)
    with pytest.raises(ValueError, match=r"irrelevant\[0\]: expected \[x, y, z\], got 0.1"):
        Task(irrelevant_m=[0.1, 0.1, 0.1, 0.2, 0.2, 0.2], **kw)  # a flat list is not two points
    with pytest.raises(ValueError, match="irrelevant: expected a list of"):
        Task(irrelevant_m=None, **kw)
    for none in ([], np.zeros(0), np.zeros((0, 3))):
        assert Task(irrelevant_m=none, **kw).irrelevant_m.shape == (0, 3)
