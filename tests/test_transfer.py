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
