"""The experiment layer: files, determinism across worker counts, resume, bad input, the CLI."""

import csv
import json
from dataclasses import replace

import numpy as np
import pytest

from stiffflop_mj.cli.main import main
from stiffflop_mj.experiments import jobs, outputs, runner
from stiffflop_mj.experiments.executors import watch_parent
from stiffflop_mj.experiments.runner import execute_experiment
from stiffflop_mj.experiments.settings import ExperimentSettings, run_seeds
from stiffflop_mj.experiments.summary import one_line_summary, success_interval
from stiffflop_mj.transfer.demonstration import write_demo_csv
from stiffflop_mj.transfer.demonstrator import record_demonstration
from stiffflop_mj.transfer.task import default_task_path, load_task


@pytest.fixture(scope="module")
def demo_csv(tmp_path_factory):
    path = tmp_path_factory.mktemp("demo") / "demo.csv"
    write_demo_csv(record_demonstration(load_task(default_task_path("tip")), seed=3).demonstration, path)
    return path


def settings(demo_csv, **kw):
    base = dict(
        experiment="tip",
        backend="kinematic",
        runs=2,
        iterations=12,
        seed=5,
        workers=1,
        task_paths=(str(default_task_path("tip")),),
        demo_path=str(demo_csv),
        video=False,
        progress=False,
    )
    base.update(kw)
    return ExperimentSettings(**base)


def load_returns(out):
    with open(out / "returns.csv") as f:
        rows = list(csv.DictReader(f))
    return np.array([[int(r["run"]), int(r["iteration"]), float(r["return"])] for r in rows])


def test_files_and_summary(demo_csv, tmp_path):
    s = settings(demo_csv)
    summary = execute_experiment(s, tmp_path)
    for name in ("config.json", "returns.csv", "arrays.npz", "summary.json", "demo.csv", "returns.png",
                 "rewards.png", "policy.png", "paths.png"):  # fmt: skip
        assert (tmp_path / name).exists(), name
    on_disk = json.loads((tmp_path / "summary.json").read_text())
    for key in ("experiment", "backend", "runs", "iterations", "seed", "wall_time_s", "arm_length_m", "task"):
        assert key in on_disk
    assert set(on_disk["demo"]) >= {"return", "via_point_distance_m", "irrelevant_distance_m", "violation_steps"}
    assert set(on_disk["final"]) >= {"return_mean", "return_std", "via_point_distance_m_mean",
                                     "irrelevant_distance_m_mean", "violation_steps_mean", "success_rate"}  # fmt: skip
    rows = load_returns(tmp_path)
    assert rows.shape == (2 * 13, 3)
    # trial 0 is the initial policy: the same return in every run, equal to the demo entry
    first = rows[rows[:, 1] == 0][:, 2]
    np.testing.assert_allclose(first, summary["demo"]["return"])
    # the refined policy is never scored below the best-so-far logic allows: the best trial >= trial 0
    for run in (0, 1):
        assert rows[rows[:, 0] == run][:, 2].max() >= first[0]
    with np.load(tmp_path / "arrays.npz", allow_pickle=False) as data:
        assert data["mask"].shape == (100, 4)
        assert data["final_q"].shape == (2, 100, 9)
    cfg = json.loads((tmp_path / "config.json").read_text())
    assert cfg["run_seeds"] == run_seeds(5, 2) and "mujoco" in cfg["version"]


def test_results_do_not_depend_on_worker_count(demo_csv, tmp_path, no_figures):
    execute_experiment(settings(demo_csv, workers=1), tmp_path / "one")
    execute_experiment(settings(demo_csv, workers=2), tmp_path / "two")
    np.testing.assert_array_equal(load_returns(tmp_path / "one"), load_returns(tmp_path / "two"))


class _Interrupt:
    """Stands in for the progress queue and interrupts the run after a number of trials."""

    def __init__(self, after):
        self.after = after

    def put(self, item):
        if item[1] >= self.after:
            raise KeyboardInterrupt


def test_resume_continues_to_the_same_result(demo_csv, tmp_path, monkeypatch, no_figures):
    s = settings(demo_csv, runs=1)
    execute_experiment(s, tmp_path / "full")
    original = runner.execute_runs

    def interrupted(run_jobs, workers, progress, **kw):
        return original(run_jobs, workers, _Interrupt(after=7), **kw)

    monkeypatch.setattr(runner, "execute_runs", interrupted)
    with pytest.raises(KeyboardInterrupt):
        execute_experiment(s, tmp_path / "cut")
    assert (tmp_path / "cut" / "runs" / "run_000" / "checkpoint.npz").exists()
    monkeypatch.setattr(runner, "execute_runs", original)
    with pytest.raises(ValueError, match="--resume"):
        execute_experiment(s, tmp_path / "cut")  # refuses to overwrite silently
    resumed = execute_experiment(s, tmp_path / "cut", resume=True)
    np.testing.assert_array_equal(load_returns(tmp_path / "full"), load_returns(tmp_path / "cut"))
    assert resumed["resumed"] and "(resumed: this call's time)" in one_line_summary(resumed)
    full = json.loads((tmp_path / "full" / "summary.json").read_text())
    assert full["resumed"] is False and "resumed" not in one_line_summary(full)
    with pytest.raises(ValueError, match="differs in iterations"):
        execute_experiment(settings(demo_csv, runs=1, iterations=5), tmp_path / "cut", resume=True)
    with pytest.raises(ValueError, match="differs in refinement"):
        execute_experiment(replace(s, floor_scale_min=0.5), tmp_path / "cut", resume=True)
    # a config lacking a setting is another configuration: resume continues only the same one
    cfg_path = tmp_path / "cut" / "config.json"
    cfg = json.loads(cfg_path.read_text())
    del cfg["refinement"]["floor_scale_min"]
    cfg_path.write_text(json.dumps(cfg))
    with pytest.raises(ValueError, match="differs in refinement"):
        execute_experiment(s, tmp_path / "cut", resume=True)


def test_a_diverging_run_is_recorded_as_failed_and_counts_against_success(demo_csv, tmp_path, monkeypatch,
                                                                           no_figures):
    from stiffflop_mj.physics.sim import SimulationDiverged

    s = settings(demo_csv, runs=3, iterations=6)
    seeds = run_seeds(s.seed, s.runs)
    original = jobs.run_refinement
    doomed = {seeds[1]}

    def diverging(prepared, task, config, seed, backend, **kw):
        if seed in doomed:
            raise SimulationDiverged(1.23, "nan in qacc (test)")
        return original(prepared, task, config, seed, backend, **kw)

    monkeypatch.setattr(jobs, "run_refinement", diverging)
    summary = execute_experiment(s, tmp_path / "one")
    assert summary["failed_runs"] == {"1": "simulation diverged at t = 1.2300 s: nan in qacc (test)"}
    assert sorted(set(load_returns(tmp_path / "one")[:, 0].astype(int))) == [0, 2]  # the others went on
    with np.load(tmp_path / "one" / "arrays.npz", allow_pickle=False) as data:
        assert data["runs"].tolist() == [0, 2] and data["final_q"].shape[0] == 2
    final = summary["final"]
    # the rate is over all 3 runs: the diverged one has no final policy, so it did not succeed
    assert final["success_rate"] == pytest.approx(final["success_runs"] / 3)
    assert final["success_runs"] <= 2
    low, high = final["success_rate_ci95"]
    assert 0.0 <= low <= final["success_rate"] <= high <= 1.0
    assert "1 failed" in one_line_summary(summary)

    doomed.update(seeds)  # every run diverges: the summary is still written, with nothing to average
    summary = execute_experiment(s, tmp_path / "all")
    assert sorted(summary["failed_runs"]) == ["0", "1", "2"]
    on_disk = json.loads((tmp_path / "all" / "summary.json").read_text())
    assert on_disk["final"]["success_rate"] == 0.0 and on_disk["final"]["return_mean"] is None
    assert on_disk["final"]["success_rate_ci95"][0] == 0.0
    assert "3 failed" in one_line_summary(summary)


def test_success_interval_is_wilsons():
    # Wilson score interval, z = 1.959964: centre (p + z^2/2n) / (1 + z^2/n), half-width
    # z sqrt(p (1 - p) / n + z^2 / 4n^2) / (1 + z^2/n); 25 of 30 by hand
    z, n, p = 1.959964, 30, 25 / 30
    centre = (p + z**2 / (2 * n)) / (1 + z**2 / n)
    half = z * np.sqrt(p * (1 - p) / n + z**2 / (4 * n**2)) / (1 + z**2 / n)
    np.testing.assert_allclose(success_interval(25, 30), [centre - half, centre + half], rtol=1e-6)
    assert success_interval(30, 30)[1] == pytest.approx(1.0) and success_interval(0, 30)[0] == 0.0
    assert success_interval(0, 0) is None
    line = one_line_summary({"experiment": "tip", "backend": "kinematic", "runs": 30, "iterations": 300,
                                "wall_time_s": 1.0, "failed_runs": {},
                                "demo": {"return": 90.0, "via_point_distance_m": [0.01]},
                                "final": {"return_mean": 95.0, "via_point_distance_m_mean": [0.001],
                                          "violation_steps_mean": 0.0, "success_rate": 25 / 30,
                                          "success_runs": 25, "success_rate_ci95": success_interval(25, 30)}})
    assert "success 0.83 (25/30, 95% CI 0.66-0.93)" in line


def test_cli_quick_and_list(demo_csv, tmp_path, capsys, no_figures):
    assert main(["list"]) == 0
    assert "tip" in capsys.readouterr().out
    code = main(["experiment", "tip", "--quick", "--iterations", "4", "--workers", "1", "--no-video",
                 "--no-progress", "--demo", str(demo_csv), "--out", str(tmp_path / "q")])  # fmt: skip
    assert code == 0
    line = capsys.readouterr().out.strip().splitlines()[-1]
    assert line.startswith("tip (kinematic, 2 x 4)") and "success" in line
    refinement = json.loads((tmp_path / "q" / "config.json").read_text())["refinement"]
    assert refinement["credit"] == "phase" and refinement["floor"] == "success"
    runs = {}
    for credit, floor in (("phase", "success"), ("episode", "fixed")):  # the second is the paper's Eq. 3
        code = main(["experiment", "tip", "--quick", "--runs", "1", "--iterations", "15", "--workers", "1",
                     "--no-video", "--no-progress", "--demo", str(demo_csv), "--out", str(tmp_path / credit),
                     "--credit", credit, "--floor", floor])  # fmt: skip
        assert code == 0
        refinement = json.loads((tmp_path / credit / "config.json").read_text())["refinement"]
        assert (refinement["credit"], refinement["floor"]) == (credit, floor)
        runs[credit] = load_returns(tmp_path / credit)
    r_phase, r_episode = runs["phase"], runs["episode"]
    np.testing.assert_array_equal(r_phase[r_phase[:, 1] < 10], r_episode[r_episode[:, 1] < 10])  # same initial draws
    assert not np.array_equal(r_phase, r_episode)  # then the credit changes the search


def test_cli_bad_input(demo_csv, tmp_path, capsys):
    bad = tmp_path / "bad.csv"
    bad.write_text("t,x,y\n0,0,0\n")
    code = main(["experiment", "tip", "--quick", "--demo", str(bad), "--out", str(tmp_path / "o")])
    assert code == 2
    err = capsys.readouterr().err
    assert "error" in err and "z" in err
    assert not (tmp_path / "o" / "config.json").exists()  # a refused start leaves no experiment behind
    quick = ["experiment", "tip", "--quick", "--runs", "1", "--iterations", "2", "--workers", "1", "--no-video",
             "--no-progress", "--out", str(tmp_path / "o")]  # fmt: skip
    assert main([*quick, "--demo", str(tmp_path / "missing.csv")]) == 2
    assert "not found" in capsys.readouterr().err
    assert main([*quick, "--demo", str(demo_csv)]) == 0  # so the corrected call needs no --overwrite
    assert (tmp_path / "o" / "config.json").exists()
    assert main(["experiment", "tip", "--quick", "--runs", "0", "--out", str(tmp_path / "o2")]) == 2
    assert main(["experiment", "tip", "--quick", "--seed", "-1", "--out", str(tmp_path / "o2")]) == 2
    assert "--seed: must be >= 0, got -1" in capsys.readouterr().err
    assert main(["experiment", "tip", "--task", str(tmp_path / "missing.json"), "--out", str(tmp_path / "o3")]) == 2
    capsys.readouterr()
    assert main(["experiment", "midpoint", "--quick", "--policy-space", "pressure", "--out", str(tmp_path / "o4")]) == 2
    assert "--policy-space: the mid-point experiment" in capsys.readouterr().err
    assert main(["experiment", "midpoint", "--quick", "--floor-shape", "motion", "--out", str(tmp_path / "o5")]) == 2
    assert "--floor-shape: 'motion'" in capsys.readouterr().err
    assert main(["experiment", "tip", "--quick", "--floor-scale-min", "0", "--out", str(tmp_path / "o6")]) == 2
    assert "--floor-scale-min: must be a number in (0, 1], got 0.0" in capsys.readouterr().err
    assert main(["experiment", "tip", "--quick", "--credit", "episode", "--floor-scale-min", "0.5",
                 "--out", str(tmp_path / "o6")]) == 2  # fmt: skip
    assert "only the success floor scales" in capsys.readouterr().err
    assert not (tmp_path / "o6").exists()
    far = json.loads(default_task_path("tip").read_text())
    far["via_points"][1] = [0.1, 0.2, 0.2]  # 0.30 m from the base; 3 links of 0.05 m, +80 %: 0.27 m
    (tmp_path / "far.json").write_text(json.dumps(far))
    assert main([*quick, "--task", str(tmp_path / "far.json"), "--out", str(tmp_path / "o6")]) == 2
    assert "via_points[1] [0.1, 0.2, 0.2] is 0.300 m from the arm's base, beyond the tip's reach of 0.270 m" in (
        capsys.readouterr().err)
    assert not (tmp_path / "o6").exists()  # refused before the folder is touched or a demonstration recorded
    far["via_points"][1] = [0.0, 0.05, 0.12]
    far["sphere"] = {"center": [0.01, 0.0, 0.12], "radius": 0.02}  # around the straight rest shape
    (tmp_path / "blocked.json").write_text(json.dumps(far))
    assert main([*quick, "--task", str(tmp_path / "blocked.json"), "--out", str(tmp_path / "o7")]) == 2
    assert "touches the body of the arm's straight rest shape" in capsys.readouterr().err
    close = json.loads(default_task_path("tip").read_text())
    close["via_points"][0] = [0.04, 0.07 - 0.025 - 0.018, 0.09]  # 18 mm from the sphere's surface: < 16 + 3 mm
    (tmp_path / "close.json").write_text(json.dumps(close))
    assert main([*quick, "--task", str(tmp_path / "close.json"), "--out", str(tmp_path / "o8")]) == 2
    err = capsys.readouterr().err
    assert "via_points[0]" in err and "18.0 mm from the sphere's surface" in err and "from 19 mm on" in err
    assert not (tmp_path / "o8").exists()
    assert not (tmp_path / "o7").exists()
    variant = json.loads(default_task_path("generalize_1").read_text())
    variant["via_points"].append([0.0, -0.05, 0.13])  # a third via-point: the mask learned on tip.json has two
    (tmp_path / "three.json").write_text(json.dumps(variant))
    generalize = ["experiment", "generalize", *quick[2:], "--task", str(tmp_path / "three.json")]
    assert main([*generalize, "--out", str(tmp_path / "o8")]) == 2
    assert "this one has 3 via-point(s), 1 irrelevant candidate(s), 4 s in 100 steps" in capsys.readouterr().err
    variant["via_points"].pop()
    variant["steps"] = 80
    (tmp_path / "steps.json").write_text(json.dumps(variant))
    assert main([*generalize[:-1], str(tmp_path / "steps.json"), "--out", str(tmp_path / "o9")]) == 2
    assert "4 s in 80 steps. Move the points but keep their number and the timing" in capsys.readouterr().err
    assert not (tmp_path / "o8").exists() and not (tmp_path / "o9").exists()
    (tmp_path / "a_file").write_text("not a folder")
    assert main([*quick[:-1], str(tmp_path / "a_file")]) == 2
    assert "--out " + str(tmp_path / "a_file") + ": exists and is not a folder" in capsys.readouterr().err
    assert main([*quick, "--demo", str(tmp_path)]) == 2
    assert "is a folder, not a demonstration CSV" in capsys.readouterr().err
    (tmp_path / "binary.json").write_bytes(b"\x80\x81")
    assert main([*quick, "--task", str(tmp_path / "binary.json")]) == 2
    assert "binary.json: not a text file" in capsys.readouterr().err


def test_cli_pressure_policy_space(demo_csv, tmp_path):
    code = main(["experiment", "tip", "--quick", "--runs", "1", "--iterations", "12", "--workers", "1", "--no-video",
                 "--no-progress", "--demo", str(demo_csv), "--out", str(tmp_path / "u"), "--policy-space", "pressure"])
    assert code == 0
    refinement = json.loads((tmp_path / "u" / "config.json").read_text())["refinement"]
    assert refinement["policy_space"] == "pressure" and refinement["floor_shape"] == "motion"
    with np.load(tmp_path / "u" / "arrays.npz") as data:
        assert np.all(np.isfinite(data["final_q"])) and data["final_q"].shape == (1, 100, 9)
    assert (tmp_path / "u" / "policy.png").exists()


def test_workers_exit_when_the_experiment_process_is_gone():
    """A killed experiment must not leave its workers running (they would write into a resumed folder)."""
    import os
    import threading

    exits: list[int] = []
    t = threading.Thread(target=watch_parent, args=(os.getppid() + 10**6,),
                         kwargs={"poll_s": 0.01, "exit_fn": exits.append})
    t.start()
    t.join(timeout=5)
    assert exits == [1]  # a parent pid that is not ours: exit at once
    alive: list[int] = []
    t = threading.Thread(target=watch_parent, args=(os.getppid(),),
                         kwargs={"poll_s": 0.01, "exit_fn": alive.append}, daemon=True)
    t.start()
    t.join(timeout=0.2)
    assert t.is_alive() and alive == []  # our parent is still there: keep watching


def test_pneumatic_backend_retargets_within_the_chambers_range(demo_csv, tmp_path, no_figures):
    """``--backend pneumatic`` prepares the initial policy within what the chambers hold, as the physics
    backend does (the kinematic backend does not), and scores trials on the projected shapes."""
    from stiffflop_mj.kinematics.arm import ContinuumArm
    from stiffflop_mj.transfer.backends import PhysicsBackend

    summary = execute_experiment(settings(demo_csv, backend="pneumatic", runs=1, iterations=6), tmp_path / "p")
    kin = execute_experiment(settings(demo_csv, runs=1, iterations=6), tmp_path / "k")
    assert summary["backend"] == "pneumatic"
    arm = ContinuumArm()
    physics = PhysicsBackend(arm, duration_s=4.0)

    def moved(q):  # how far the projection onto the chambers' range moves the commanded tip [m] (T,)
        return np.linalg.norm(arm.forward(physics.project(q))[0] - arm.forward(q)[0], axis=1)

    with np.load(tmp_path / "p" / "arrays.npz") as p, np.load(tmp_path / "k" / "arrays.npz") as k:
        held, kinematic = moved(p["initial_q"]), moved(k["initial_q"])
    # measured (demo seed 3): median 1.7 against 31.6 mm, mean 15.6 against 36.8 mm. Where this demonstration
    # asks for bends the chambers cannot hold under the motion's loads (around its first via-point) the
    # re-solved q(t) still leaves the range, so the upper percentiles are closer (90th: 48 against 83 mm)
    assert np.median(held) < 0.25 * np.median(kinematic)
    assert held.mean() < 0.6 * kinematic.mean()
    assert summary["demo"]["return"] != kin["demo"]["return"]


def test_video_shows_what_the_arm_is_commanded(demo_csv, tmp_path, monkeypatch, no_figures):
    """The video renders the best final policy's q(t) as the backend commands it (within the chambers'
    range for the pneumatic and physics arms), not the policy's raw request."""
    from stiffflop_mj.kinematics.arm import ContinuumArm
    from stiffflop_mj.transfer.backends import PhysicsBackend

    shown = {}
    monkeypatch.setattr(outputs, "write_video", lambda settings, task, q, path, tip=None: shown.update(q=q))
    summary = execute_experiment(settings(demo_csv, backend="pneumatic", runs=2, iterations=6, video=True),
                                    tmp_path)  # fmt: skip
    assert "video.mp4" in summary["figures"]
    with np.load(tmp_path / "arrays.npz") as data:
        requests = data["final_q"]
    physics = PhysicsBackend(ContinuumArm(), duration_s=4.0)
    assert any(np.array_equal(shown["q"], physics.project(q)) for q in requests)
    assert not any(np.array_equal(shown["q"], q) for q in requests)  # the projection changed something


def test_policy_space_defaults_follow_the_backend():
    """The policy over the chambers' pressures is the default where the chambers' range applies (physics,
    pneumatic); the kinematic model and the mid-point policy keep the paper's q. The exploration floor is
    shaped by the tip's motion in both spaces; the mid-point policy keeps the policy-shaped floor."""
    def refinement(**kw):
        base = dict(experiment="tip", backend="physics", runs=1, iterations=1, seed=0, workers=1)
        return ExperimentSettings(**{**base, **kw}).refinement()

    def space(**kw):
        return refinement(**kw).policy_space

    assert space() == space(backend="pneumatic") == "pressure"
    assert space(backend="kinematic") == space(experiment="midpoint") == "q"
    assert space(policy_space="q") == "q" and space(backend="kinematic", policy_space="pressure") == "pressure"

    def floor(**kw):
        return refinement(**kw).floor_shape

    assert floor() == floor(backend="pneumatic") == floor(backend="kinematic") == floor(policy_space="q") == "motion"
    assert floor(experiment="midpoint") == "policy"
    assert floor(floor_shape="policy") == "policy"
    assert floor(backend="kinematic", floor_shape="isotropic") == "isotropic"


@pytest.mark.parametrize("n_links", [2, 4])
@pytest.mark.parametrize("backend", ["physics", "pneumatic"])
def test_other_arm_designs_run_end_to_end(demo_csv, tmp_path, n_links, backend, no_figures):
    """The tip experiment on arms of 2 and 4 segments: the model, the chambers' range, the pressure policy
    and its exploration floor are built for any K (1 run x 12 trials)."""
    out = tmp_path / "o"
    code = main(["experiment", "tip", "--backend", backend, "--n-links", str(n_links), "--runs", "1",
                 "--iterations", "12", "--workers", "1", "--no-video", "--no-progress", "--demo", str(demo_csv),
                 "--out", str(out)])  # fmt: skip
    assert code == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["arm_length_m"] == pytest.approx(0.05 * n_links) and summary["backend"] == backend
    with np.load(out / "arrays.npz") as data:
        assert data["final_q"].shape == (1, 100, 3 * n_links) and np.all(np.isfinite(data["final_body"]))
    returns = np.loadtxt(out / "returns.csv", delimiter=",", skiprows=1)
    assert returns.shape == (13, 3) and np.all(np.isfinite(returns[:, 2]))
    assert np.isfinite(summary["final"]["return_mean"]) and summary["demo"]["return"] == pytest.approx(returns[0, 2])


def test_out_refuses_a_folder_that_is_not_this_experiment(demo_csv, tmp_path, capsys, no_figures):
    """A user's folder is never overwritten silently; the refusal comes before any work and names --out."""
    user = tmp_path / "mine"
    user.mkdir()
    (user / "demo.csv").write_text("my data\n")
    (user / "summary.json").write_text("{}\n")
    quick = ["experiment", "tip", "--quick", "--runs", "1", "--iterations", "2", "--workers", "1", "--no-video",
             "--no-progress", "--demo", str(demo_csv)]  # fmt: skip
    assert main([*quick, "--out", str(user)]) == 2
    err = capsys.readouterr().err.strip()
    assert err == (f"stiffflop experiment: error: --out {user}: the folder is not empty and holds no experiment; "
                   "give another --out, or --overwrite to delete what it holds")  # fmt: skip
    assert (user / "demo.csv").read_text() == "my data\n" and sorted(p.name for p in user.iterdir()) == [
        "demo.csv", "summary.json"]
    assert main([*quick, "--out", str(user), "--resume"]) == 2  # resume continues only an experiment
    assert (user / "demo.csv").read_text() == "my data\n"
    (tmp_path / "a_file").write_text("x")
    assert main([*quick, "--out", str(tmp_path / "a_file" / "sub")]) == 2
    assert "a_file is a file, not a folder" in capsys.readouterr().err
    (user / "config.json").write_text('{"experiment": "tip", "seed"')  # an experiment whose config is cut off
    assert main([*quick, "--out", str(user), "--resume"]) == 2
    assert f"--out {user}: its config.json is damaged (JSONDecodeError" in capsys.readouterr().err
    assert main([*quick, "--out", str(user), "--address", "1.2.3.4:6379"]) == 2
    assert "--address 1.2.3.4:6379 is used only with --executor ray" in capsys.readouterr().err
    assert main([*quick, "--out", str(user), "--overwrite"]) == 0
    assert (user / "config.json").exists() and (user / "demo.csv").read_text() != "my data\n"


def test_quick_shows_the_method_working(tmp_path, capsys, no_figures):
    """``--quick`` as documented: the printed line shows the return improving on the start and on the
    demonstration (the paper's start), both via-points reached closer than the demonstration passes
    them, and at least one run succeeding."""
    assert main(["experiment", "tip", "--quick", "--workers", "1", "--no-video", "--no-progress",
                 "--out", str(tmp_path / "q")]) == 0  # fmt: skip
    line = capsys.readouterr().out.strip().splitlines()[-1]
    assert line.startswith("tip (kinematic, 2 x 300): return ")
    gain = int(line.split("(")[2].split(" %")[0])
    summary = json.loads((tmp_path / "q" / "summary.json").read_text())
    paper = summary["paper_start"]
    demo_via, final_via = paper["via_point_distance_m"], summary["final"]["via_point_distance_m_mean"]
    assert gain >= 3 and all(f < 0.5 * d for f, d in zip(final_via, demo_via, strict=True)), line  # 103 -> 107
    assert paper["runs_better"] == 2 and summary["final"]["return_mean"] > 1.2 * paper["return"], line
    assert summary["final"]["success_runs"] >= 1, line


def test_ctrl_c_stops_the_pool_at_once_and_the_run_resumes(tmp_path):
    """Ctrl-C (SIGINT to the process group, as a terminal sends it) ends a pooled experiment within
    seconds with status 130 and no worker left running; --resume then completes it."""
    import os
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "q"
    cmd = [sys.executable, "-c", "import sys; from stiffflop_mj.cli.main import main; sys.exit(main())",
           "experiment", "tip", "--quick", "--workers", "2",
           "--no-video", "--no-progress", "--out", str(out)]  # fmt: skip
    proc = subprocess.Popen(cmd, start_new_session=True, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))  # fmt: skip
    deadline = time.monotonic() + 120
    while not list(out.glob("runs/run_*/checkpoint.npz")) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert proc.poll() is None, proc.communicate()
    os.killpg(proc.pid, signal.SIGINT)
    t0 = time.monotonic()
    _, err = proc.communicate(timeout=30)
    assert proc.returncode == 130 and "interrupted" in err and time.monotonic() - t0 < 10.0
    def group_alive() -> bool:
        try:
            os.killpg(proc.pid, 0)
        except ProcessLookupError:
            return False
        return True

    while group_alive() and time.monotonic() - t0 < 10.0:
        time.sleep(0.1)
    assert not group_alive()  # the whole group is gone: no worker runs on
    assert not (out / "summary.json").exists()
    assert main(["experiment", "tip", "--quick", "--workers", "1", "--no-video", "--no-progress", "--out", str(out),
                 "--resume"]) == 0  # fmt: skip
    assert (out / "summary.json").exists()


def test_an_adapted_start_is_reported_beside_the_papers(demo_csv, tmp_path, no_figures):
    """With the adapted start (--init adapt) the summary also scores the paper's start, and that score is
    the initial return of the same experiment run from the paper's start (--init demo), which has no
    separate entry; the one-line summary counts the runs that end above it."""
    adapted = execute_experiment(settings(demo_csv, runs=1, iterations=2, init="adapt"), tmp_path / "adapt")
    paper = execute_experiment(settings(demo_csv, runs=1, iterations=2, init="demo"), tmp_path / "demo")
    assert "paper_start" not in paper and "paper's start" not in one_line_summary(paper)
    start = adapted["paper_start"]
    assert start["return"] == pytest.approx(paper["demo"]["return"], rel=1e-12)
    assert start["via_point_distance_m"] == pytest.approx(paper["demo"]["via_point_distance_m"], rel=1e-12)
    assert adapted["demo"]["return"] != pytest.approx(start["return"], rel=1e-6)
    better = int(adapted["final"]["return_mean"] > start["return"])
    assert start["runs_better"] == better
    assert f"{better}/1 above the paper's start ({start['return']:.2f})" in one_line_summary(adapted)
