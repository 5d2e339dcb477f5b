"""The execution backends: what each one commands the arm, and how well the pneumatic model predicts the
simulated arm."""

import numpy as np
import pytest

from stiffflop_mj.kinematics.arm import ContinuumArm
from stiffflop_mj.transfer.backends import BACKENDS, KinematicBackend, PhysicsBackend, PneumaticBackend, make_backend
from stiffflop_mj.transfer.demonstrator import record_demonstration
from stiffflop_mj.transfer.refinement import demo_path, retarget
from stiffflop_mj.transfer.task import default_task_path, load_task


@pytest.fixture(scope="module")
def request_q():
    """The kinematic retarget of the tip demonstration: shapes within the kinematic limits, about half of
    which the chambers cannot hold (tests/test_transfer.py)."""
    task = load_task(default_task_path("tip"))
    arm = ContinuumArm()
    q, _ = retarget(arm, demo_path(arm, task, record_demonstration(task, seed=0).demonstration))
    return arm, task, q


def test_pneumatic_predicts_the_simulated_arm_far_better_than_the_kinematic_model(request_q):
    arm, task, q = request_q
    physics = PhysicsBackend(arm, duration_s=task.duration_s)
    pneumatic = PneumaticBackend(arm, duration_s=task.duration_s)
    measured = physics.execute(q)[:, -1]
    err_pneumatic = np.linalg.norm(pneumatic.execute(q)[:, -1] - measured, axis=1)
    err_kinematic = np.linalg.norm(KinematicBackend(arm).execute(q)[:, -1] - measured, axis=1)
    # the chambers' range is most of what the kinematic model misses (medians about 3 against 15 mm,
    # 90th percentiles about 12 against 54 mm); the rest is the simulated arm's tracking with saturated
    # chambers (gravity sag, the motion's lag)
    assert np.median(err_kinematic) > 0.05 * arm.length_m  # the request is really out of range
    assert np.median(err_pneumatic) < 0.25 * np.median(err_kinematic)
    assert np.percentile(err_pneumatic, 90) < 0.3 * np.percentile(err_kinematic, 90)


def test_project_is_what_each_backend_commands(request_q):
    arm, task, q = request_q
    physics = PhysicsBackend(arm, duration_s=task.duration_s)
    pneumatic = make_backend("pneumatic", arm, duration_s=task.duration_s)
    np.testing.assert_array_equal(KinematicBackend(arm).project(q), arm.clip_to_limits(q))
    held = physics.project(q)
    np.testing.assert_array_equal(pneumatic.project(q), held)
    np.testing.assert_array_equal(pneumatic.execute(q), arm.backbone(held, 10))
    moved = np.linalg.norm(arm.forward(held)[0] - arm.forward(q)[0], axis=1)
    assert 0.3 < np.mean(moved > 1e-3) < 1.0  # part of the request is projected, not all of it
    # the same limits, so refinement.prepare retargets both to the same initial policy
    a, b = physics.limits(q), pneumatic.limits(q)
    np.testing.assert_array_equal(a.matrix, b.matrix)
    np.testing.assert_array_equal(a.offset, b.offset)
    assert (pneumatic.smoothing_s, pneumatic.name) == (physics.smoothing_s, "pneumatic")


def test_backend_names_and_bad_inputs(request_q):
    arm, task, q = request_q
    assert BACKENDS == ("physics", "pneumatic", "kinematic")
    with pytest.raises(ValueError, match="unknown backend 'rigid'.*pneumatic"):
        make_backend("rigid", arm, duration_s=4.0)
    from stiffflop_mj.physics import scene_for_task

    with pytest.raises(ValueError, match="only the physics backend"):
        make_backend("pneumatic", arm, duration_s=4.0, scene=scene_for_task(task.via_points_m, arm_radius_m=0.01))
    pneumatic = PneumaticBackend(arm, duration_s=task.duration_s)
    bad = q.copy()
    bad[3, 1] = np.nan
    with pytest.raises(ValueError, match="q_traj: contains NaN"):
        pneumatic.execute(bad)
    with pytest.raises(ValueError, match="q_traj: expected shape"):
        pneumatic.project(q[:, :4])


def test_the_scene_backend_records_organ_contacts_and_the_trocar_error():
    """At rest in the scene, the arm touches no organ and its base stays at the cannula's inner mouth."""
    from stiffflop_mj.physics import scene_for_task

    arm = ContinuumArm()
    task = load_task(default_task_path("tip"))
    backend = make_backend("physics", arm, duration_s=0.2, scene=scene_for_task(task.via_points_m, arm_radius_m=0.01))
    rest = np.tile(arm.rest_q(), (5, 1))
    body = backend.execute(rest)
    assert body.shape == arm.backbone(rest, 10).shape  # (T, K x 10 + 1, 3)
    assert np.abs(body - arm.backbone(rest, 10)).max() < 0.02 * arm.length_m
    assert set(backend.last_contact_n) == {"organ_liver", "organ_balloon"}
    assert max(backend.last_contact_n.values()) == 0.0
    assert 0.0 <= backend.last_trocar_error_m < 1e-3


@pytest.mark.slow
def test_physics_returns_do_not_depend_on_the_worker_count(tmp_path, no_figures):
    """Runs on the physics backend (rollouts in C) give the same returns on one or two worker processes."""
    import csv

    from stiffflop_mj.experiments.runner import execute_experiment
    from stiffflop_mj.experiments.settings import ExperimentSettings
    from stiffflop_mj.transfer.demonstration import write_demo_csv

    task_path = default_task_path("tip")
    demo = tmp_path / "demo.csv"
    write_demo_csv(record_demonstration(load_task(task_path), seed=3).demonstration, demo)
    returns = {}
    for workers in (1, 2):
        s = ExperimentSettings(experiment="tip", backend="physics", runs=2, iterations=3, seed=5, workers=workers,
                               task_paths=(str(task_path),), demo_path=str(demo), video=False, progress=False)
        execute_experiment(s, tmp_path / f"w{workers}")
        with open(tmp_path / f"w{workers}" / "returns.csv") as f:
            returns[workers] = [(r["run"], r["iteration"], float(r["return"])) for r in csv.DictReader(f)]
    assert len(returns[1]) == 2 * 4
    assert returns[1] == returns[2]
