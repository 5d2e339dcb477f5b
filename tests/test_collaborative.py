"""Mid-point control: the surgeon's cut path, the mid-point pipeline and its backend."""

import dataclasses

import numpy as np
import pytest

from stiffflop_mj.backends import KinematicBackend
from stiffflop_mj.collaborative import CollaborativeBackend, cut_path, prepare_midpoint
from stiffflop_mj.demonstrator import record_demonstration
from stiffflop_mj.kinematics import ContinuumArm
from stiffflop_mj.task import default_task_path, load_task
from stiffflop_mj.transfer import RefinementConfig, evaluate_policy


def test_cut_path_visits_every_corner_and_rests_there():
    task = load_task(default_task_path("midpoint"))
    path = cut_path(task)
    assert path.shape == (task.steps, 3)
    np.testing.assert_allclose(path[0], task.cut_m[0])
    np.testing.assert_allclose(path[-1], task.cut_m[-1])
    for corner in task.cut_m:  # minimum-jerk legs stop at each corner
        assert np.linalg.norm(path - corner, axis=1).min() < 2e-3
    with pytest.raises(ValueError, match="cut"):
        cut_path(dataclasses.replace(task, cut_m=None))


def test_midpoint_pipeline_keeps_the_tip_on_the_cut():
    arm = ContinuumArm()
    task = load_task(default_task_path("midpoint"))
    demo = record_demonstration(load_task(default_task_path("tip")), seed=2).demonstration
    config = RefinementConfig(point_s=1.5)
    prep, tip, q_ref = prepare_midpoint(arm, task, demo, config)
    assert prep.names == ["via1", "via2", "sphere"]
    assert prep.mask.shape == (task.steps, 3) and np.all(prep.mask >= 0)
    assert prep.policy0.n_outputs == 3  # the policy is over the mid-point path
    backend = CollaborativeBackend(KinematicBackend(arm), tip, q_ref, 1.5)
    ev, mid, body = evaluate_policy(prep, task, prep.policy0, backend, config)
    assert np.abs(np.linalg.norm(body[:, -1] - tip, axis=1)).max() < 1e-4  # the tip follows the surgeon
    np.testing.assert_allclose(ev.point_path, body[:, 15])  # s = 1.5 with 10 samples per link
    with pytest.raises(ValueError, match="point_s"):
        prepare_midpoint(arm, task, demo, RefinementConfig())
