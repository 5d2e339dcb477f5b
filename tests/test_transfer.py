"""The refinement settings of the skill-transfer pipeline."""

import numpy as np
import pytest

from stiffflop_mj.demonstrator import record_demonstration
from stiffflop_mj.kinematics import ContinuumArm
from stiffflop_mj.rwem import RewardWeightedEM
from stiffflop_mj.task import default_task_path, load_task
from stiffflop_mj.transfer import RefinementConfig, new_run_state, prepare


def test_exploration_is_shaped_by_the_policys_own_variances():
    task = load_task(default_task_path("tip"))
    arm = ContinuumArm()
    demo = record_demonstration(task, seed=0).demonstration
    prepared = prepare(arm, task, demo, RefinementConfig())
    v = prepared.policy0.theta_variances()
    shaped = RewardWeightedEM.from_state_dict(new_run_state(prepared, RefinementConfig(), 0).optimizer)
    iso = RewardWeightedEM.from_state_dict(
        new_run_state(prepared, RefinementConfig(exploration="isotropic"), 0).optimizer)
    np.testing.assert_allclose(np.diag(shaped.min_cov), 0.01**2 * v / v.mean())
    np.testing.assert_allclose(shaped.min_cov, np.diag(np.diag(shaped.min_cov)))
    np.testing.assert_allclose(np.diag(iso.min_cov), np.full(v.size, 0.01**2))
    assert v.max() / v.min() > 10  # the shaping matters: the coordinates' spreads differ widely
    with pytest.raises(ValueError, match="exploration"):
        RefinementConfig(exploration="wide")


def test_retargeting_within_the_physics_arms_limits():
    """With the physics backend the retargeted q(t) stays within what the chambers hold under the
    motion's loads, and the simulated arm executing it follows the (rescaled) demonstration; the
    kinematic retarget asks for shapes the chambers cannot hold and its executed tip strays far more.
    The kinematic backend (no limits) leaves the retarget unchanged."""
    from stiffflop_mj.backends import KinematicBackend, PhysicsBackend

    task = load_task(default_task_path("tip"))
    arm = ContinuumArm()
    demo = record_demonstration(task, seed=0).demonstration
    physics = PhysicsBackend(arm, duration_s=task.duration_s)
    plain = prepare(arm, task, demo, RefinementConfig())
    held = prepare(arm, task, demo, RefinementConfig(), backend=physics)
    same = prepare(arm, task, demo, RefinementConfig(), backend=KinematicBackend(arm))
    np.testing.assert_array_equal(same.q_retarget, plain.q_retarget)
    from stiffflop_mj.control import clip_to_actuation, motion_loads

    assert held.retarget_error_m.max() < 1e-3  # still on the demonstration in the model

    def held_fraction(q):  # share of samples the chambers hold as commanded (projection moves the tip < 0.1 mm)
        q_held = clip_to_actuation(physics._params, q, load_offset=motion_loads(physics._controller, q, 4.0))
        return np.mean(np.linalg.norm(arm.forward(q_held)[0] - arm.forward(q)[0], axis=1) < 1e-4)

    assert held_fraction(held.q_retarget) > 0.8 > 0.5 > held_fraction(plain.q_retarget)
    err_held = np.linalg.norm(physics.execute(held.q_retarget)[:, -1] - held.demo_path_m, axis=1)
    err_plain = np.linalg.norm(physics.execute(plain.q_retarget)[:, -1] - plain.demo_path_m, axis=1)
    # the measured tip on the demonstration wherever the shapes are held (the end, near the rest shape
    # that gravity stretches, is not): 90 % of the samples within 0.01 L; the kinematic retarget strays
    assert np.percentile(err_held, 90) < 0.01 * arm.length_m
    assert np.percentile(err_plain, 50) > 5.0 * np.percentile(err_held, 90)
