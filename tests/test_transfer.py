"""The refinement settings of the skill-transfer pipeline."""

from dataclasses import replace

import numpy as np
import pytest

from stiffflop_mj.kinematics.arm import ContinuumArm
from stiffflop_mj.learning.rwem import RewardWeightedEM
from stiffflop_mj.transfer.demonstrator import record_demonstration
from stiffflop_mj.transfer.refinement import RefinementConfig, new_run_state, prepare
from stiffflop_mj.transfer.task import default_task_path, load_task


def test_exploration_is_shaped_by_the_policys_own_variances():
    task = load_task(default_task_path("tip"))
    arm = ContinuumArm()
    demo = record_demonstration(task, seed=0).demonstration
    prepared = prepare(arm, task, demo, RefinementConfig())
    v = prepared.policy0.theta_variances()
    shaped = RewardWeightedEM.from_state_dict(
        new_run_state(prepared, RefinementConfig(floor_shape="policy"), 0).optimizer)
    iso = RewardWeightedEM.from_state_dict(
        new_run_state(prepared, RefinementConfig(exploration="isotropic", floor_shape="isotropic"), 0).optimizer)
    np.testing.assert_allclose(np.diag(shaped.min_cov), 0.01**2 * v / v.mean())
    np.testing.assert_allclose(shaped.min_cov, np.diag(np.diag(shaped.min_cov)))
    np.testing.assert_allclose(np.diag(iso.min_cov), np.full(v.size, 0.01**2))
    assert v.max() / v.min() > 10  # the shaping matters: the coordinates' spreads differ widely
    with pytest.raises(ValueError, match="exploration"):
        RefinementConfig(exploration="wide")
    # the floor alone can be isotropic: the initial covariance keeps the policy's shape
    mixed = RewardWeightedEM.from_state_dict(
        new_run_state(prepared, RefinementConfig(floor_shape="isotropic"), 0).optimizer)
    np.testing.assert_allclose(np.diag(mixed.min_cov), np.full(v.size, 0.01**2))
    np.testing.assert_allclose(np.diag(mixed.cov), np.diag(shaped.cov))
    assert not np.allclose(np.diag(mixed.cov), np.diag(iso.cov))


def test_floor_shape_defaults_follow_the_controlled_point():
    assert RefinementConfig().floor_shape == RefinementConfig(policy_space="pressure").floor_shape == "motion"
    assert RefinementConfig(point_s=1.5).floor_shape == "policy"  # the mid-point keeps the exploration's shape
    assert RefinementConfig(credit="episode").floor_shape == "policy"  # and Eq. 3 as written
    assert RefinementConfig(point_s=1.5, exploration="isotropic").floor_shape == "isotropic"
    assert RefinementConfig(policy_space="pressure", floor_shape="policy").floor_shape == "policy"
    assert RefinementConfig(policy_space="pressure").to_dict()["floor_shape"] == "motion"
    with pytest.raises(ValueError, match="floor_shape"):
        RefinementConfig(floor_shape="round")
    for bad in (0.0, -1.0, float("nan"), "0.1", True):
        with pytest.raises(ValueError, match="floor_ridge"):
            RefinementConfig(floor_ridge=bad)  # type: ignore[arg-type]


@pytest.mark.parametrize("space", ["q", "pressure"])
def test_motion_floor_is_isotropic_in_the_tips_motion(space):
    """Sigma_0 of the "motion" shape moves the tip about equally in every direction it can move: along the
    eigenvectors of each group's Gauss-Newton metric (recomputed here from the executed tip path of the
    kinematic backend, with another finite-difference step), the tip's variance per unit of metric is
    m / (m + ridge) after normalization, so within a factor 2 over the directions with m >= ridge. The
    isotropic floor spreads it by the metric's range: over the weak directions too (m > 0.01, which the
    tip still follows), the shaped floor is at least 5x more even in every group (by (m_max + ridge) /
    (m + ridge) >= 5.5, since m_max >= 1; measured 20-50x). The block structure follows the credit
    groups, and prepare computes it once (new_run_state reuses it)."""
    from stiffflop_mj.transfer.backends import KinematicBackend
    from stiffflop_mj.transfer.refinement import motion_floor, policy_trajectory

    task = load_task(default_task_path("tip"))
    arm = ContinuumArm()
    demo = record_demonstration(task, seed=0).demonstration
    config = RefinementConfig(policy_space=space)
    prepared = prepare(arm, task, demo, config)
    assert len(prepared.floors) == 1  # computed by prepare
    floor = motion_floor(prepared, config)
    P = floor.shape[0]
    assert np.isclose(np.trace(floor) / P, 1.0) and np.all(np.linalg.eigvalsh(floor) > 0)
    groups = prepared.policy0.component_of_theta()
    np.testing.assert_array_equal(floor[groups[:, None] != groups[None, :]], 0.0)  # block-diagonal
    opt = RewardWeightedEM.from_state_dict(new_run_state(prepared, config, 0).optimizer)
    np.testing.assert_allclose(opt.min_cov, 0.01**2 * floor)

    backend = KinematicBackend(arm)
    theta0, h = prepared.policy0.to_theta(), 1e-3

    def tip(theta):
        return backend.execute(policy_trajectory(prepared, prepared.policy0.with_theta(theta)))[:, -1].reshape(-1)

    J = np.stack([(tip(theta0 + h * e) - tip(theta0 - h * e)) / (2 * h) for e in np.eye(P)], axis=1)
    for g in range(groups.max() + 1):
        ix = np.flatnonzero(groups == g)
        metric = J[:, ix].T @ J[:, ix]
        metric /= np.trace(metric) / ix.size
        m, V = np.linalg.eigh(metric)
        seen = m >= config.floor_ridge
        assert 3 <= seen.sum() < ix.size  # the tip moves in a few directions of the group, not all
        per_unit = np.einsum("pk,pq,qk->k", V, floor[np.ix_(ix, ix)], V) * m  # tip variance along each
        shaped = per_unit[seen] / per_unit[seen].max()
        assert shaped.min() > 0.45, shaped
        weak = m > 0.01
        even_shaped = (per_unit[weak] / per_unit[weak].max()).min()
        even_isotropic = m[weak].min() / m[weak].max()  # the isotropic floor's tip variance is m itself
        assert even_shaped > 5 * even_isotropic, (even_shaped, even_isotropic)


def test_retargeting_within_the_physics_arms_limits():
    """With the physics backend the retargeted q(t) stays within what the chambers hold under the
    motion's loads, and the simulated arm executing it follows the (rescaled) demonstration; the
    kinematic retarget asks for shapes the chambers cannot hold and its executed tip strays far more.
    The kinematic backend (no limits) leaves the retarget unchanged."""
    from stiffflop_mj.transfer.backends import KinematicBackend, PhysicsBackend

    task = load_task(default_task_path("tip"))
    arm = ContinuumArm()
    demo = record_demonstration(task, seed=0).demonstration
    physics = PhysicsBackend(arm, duration_s=task.duration_s)
    plain = prepare(arm, task, demo, RefinementConfig())
    held = prepare(arm, task, demo, RefinementConfig(), backend=physics)
    same = prepare(arm, task, demo, RefinementConfig(), backend=KinematicBackend(arm))
    np.testing.assert_array_equal(same.q_retarget, plain.q_retarget)
    from stiffflop_mj.physics.control import clip_to_actuation, motion_loads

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


@pytest.fixture(scope="module")
def tip_prepared():
    task = load_task(default_task_path("tip"))
    arm = ContinuumArm()
    demo = record_demonstration(task, seed=0).demonstration
    return task, arm, prepare(arm, task, demo, RefinementConfig())


def test_phase_credits_split_the_return_by_when_each_component_acts(tip_prepared):
    from stiffflop_mj.transfer.backends import KinematicBackend
    from stiffflop_mj.transfer.objectives import Evaluation
    from stiffflop_mj.transfer.refinement import evaluate_policy, phase_credits

    task, arm, p = tip_prepared
    config = RefinementConfig()
    ev, _, _ = evaluate_policy(p, task, p.policy0, KinematicBackend(arm), config)
    c = phase_credits(p, p.policy0, ev)
    assert c.shape == (p.policy0.n_components,) and np.all(c >= 0)
    np.testing.assert_allclose(c.sum(), ev.ret, rtol=1e-12)
    # rewards earned only in the first tenth of the motion credit the component active then
    H = p.policy0.responsibilities(p.t_norm)
    early = np.zeros_like(ev.rewards)
    n = len(early) // 10
    early[:n] = 1.0
    ev_early = Evaluation(ev.point_path, early, float(np.sum(p.mask * early)), ev.via_point_distance_m,
                          ev.irrelevant_distance_m, 0)  # fmt: skip
    c_early = phase_credits(p, p.policy0, ev_early)
    first = int(np.argmax(H[:n].sum(0)))
    assert np.argmax(c_early) == first and c_early[first] > 0.9 * c_early.sum()
    # the optimizer's groups follow the packing of theta: component i's mu_i and a_i,1
    es = RewardWeightedEM.from_state_dict(new_run_state(p, config, 0).optimizer)
    K, P = p.policy0.n_components, p.policy0.n_params
    np.testing.assert_array_equal(es.groups, np.repeat(np.arange(K), P // K))
    episode = RewardWeightedEM.from_state_dict(new_run_state(p, RefinementConfig(credit="episode"), 0).optimizer)
    assert episode.n_groups == 1
    with pytest.raises(ValueError, match="credit"):
        RefinementConfig(credit="time")
    assert es.floor_rule == "success"  # the default floor with the phase credit
    assert episode.floor_rule == "fixed"  # the episode credit alone is Eq. 3 as written
    assert RefinementConfig(credit="episode", floor="success").floor == "success"
    fixed = RewardWeightedEM.from_state_dict(new_run_state(p, RefinementConfig(floor="fixed"), 0).optimizer)
    assert fixed.floor_rule == "fixed"
    with pytest.raises(ValueError, match="floor"):
        RefinementConfig(floor="adaptive")
    assert es.floor_scale_min == 1.0  # by default Sigma_0 is the minimum exploration (Eq. 3's meaning)
    finer = RewardWeightedEM.from_state_dict(new_run_state(p, RefinementConfig(floor_scale_min=0.1), 0).optimizer)
    assert finer.floor_scale_min == 0.1
    for bad in (0.0, 1.5, float("nan"), True):
        with pytest.raises(ValueError, match="floor_scale_min"):
            RefinementConfig(floor_scale_min=bad)
    with pytest.raises(ValueError, match="only the success floor"):
        RefinementConfig(floor="fixed", floor_scale_min=0.5)
    with pytest.raises(ValueError, match="only the success floor"):
        RefinementConfig(credit="episode", floor_scale_min=0.5)  # the episode credit's floor is fixed


def test_the_best_final_policy_is_the_highest_return_executed(tip_prepared):
    """``final="best"``: the same search; the run returns the mean or the best trial, whichever scored
    higher, with that policy's own evaluation. The search mean's settings (and hash) do not mention it."""
    from stiffflop_mj.transfer.backends import KinematicBackend
    from stiffflop_mj.transfer.refinement import evaluate_policy, run_refinement

    task, arm, p = tip_prepared
    backend = KinematicBackend(arm)
    swapped = 0
    for seed in range(3):
        mean = run_refinement(p, task, RefinementConfig(iterations=15, final="mean"), seed, backend)
        best = run_refinement(p, task, RefinementConfig(iterations=15, final="best"), seed, backend)
        np.testing.assert_array_equal(best.returns, mean.returns)  # the search is the same
        assert best.final.ret == max(mean.final.ret, float(mean.returns.max()))
        if best.final.ret > mean.final.ret:
            swapped += 1
            trial = int(np.argmax(mean.returns))
            assert not np.array_equal(best.final_theta, mean.final_theta)
            again, _, _ = evaluate_policy(p, task, p.policy0.with_theta(best.final_theta), backend, RefinementConfig())
            assert again.ret == mean.returns[trial]
            np.testing.assert_array_equal(best.final_body, backend.execute(best.final_q))
        else:
            np.testing.assert_array_equal(best.final_theta, mean.final_theta)
    assert swapped >= 1
    assert "final" not in RefinementConfig(final="mean").to_dict()
    assert RefinementConfig().to_dict()["final"] == "best"  # the default for the tip with the phase credit
    assert RefinementConfig(point_s=1.5).final == "mean" and RefinementConfig(credit="episode").final == "mean"
    with pytest.raises(ValueError, match="final: one of 'mean', 'best', got 'last'"):
        RefinementConfig(final="last")


def _worse_distances(prepared, task, arm, config: RefinementConfig, seeds: int = 8) -> list[float]:
    """The worse via-point distance [m] of the search mean after a kinematic run, one per seed."""
    from stiffflop_mj.transfer.backends import KinematicBackend
    from stiffflop_mj.transfer.refinement import run_refinement

    return [
        float(run_refinement(prepared, task, replace(config, final="mean"), seed,
                             KinematicBackend(arm)).final.via_point_distance_m.max())
        for seed in range(seeds)
    ]


@pytest.mark.slow  # about a minute
def test_phase_credit_refines_the_tip_skill_faster_than_episode_credit(tip_prepared):
    """Kinematic tip task, 8 seeds x 200 trials, both with the fixed floor shaped by the policy (the credit
    alone): the worse via-point distance of the search mean. With the body's surface kept off the sphere
    (16 mm around the backbone), the via-point beside it is harder for both credits: measured with MuJoCo 4.2.0,
    the medians are 3.1 mm (phase) and 12.2 mm (episode), phase closer at every seed: the comparison holds,
    the 3 mm bound on the phase median does not (this test fails with MuJoCo 4.2.0)."""
    task, arm, p = tip_prepared
    worse = {
        credit: _worse_distances(p, task, arm, RefinementConfig(iterations=200, credit=credit, floor="fixed",
                                                                floor_shape="policy", snapshots=0))
        for credit in ("phase", "episode")
    }  # fmt: skip
    assert np.median(worse["phase"]) < 0.75 * np.median(worse["episode"])
    assert np.median(worse["phase"]) < 0.02 * arm.length_m


@pytest.mark.slow  # about a minute
def test_success_floor_reaches_moved_via_points_faster_than_the_fixed_floor(tip_prepared):
    """generalize_3 (both via-points moved from the demonstration's), kinematic, 8 seeds x 200 trials, the
    mask and initial policy of the tip demonstration, the floor shaped by the policy (the rule alone): the
    worse via-point distance."""
    _, arm, p = tip_prepared
    moved = load_task(default_task_path("generalize_3"))
    worse = {
        floor: _worse_distances(p, moved, arm, RefinementConfig(iterations=200, floor=floor, floor_shape="policy",
                                                                snapshots=0))
        for floor in ("success", "fixed")
    }  # fmt: skip
    # measured with MuJoCo 4.2.0: closer in 6 of the 8 seeds (so this test fails), median 5.8 against 17.2 mm
    success, fixed = np.array(worse["success"]), np.array(worse["fixed"])
    assert np.sum(success < fixed) >= 7  # paired by seed: the same initial samples
    assert np.median(success) < 0.6 * np.median(fixed)


@pytest.mark.slow  # about a minute
def test_motion_floor_reaches_a_far_moved_via_point_faster_than_the_isotropic_floor():
    """generalize_2 (the second via-point moved 59 mm from the demonstration's path) within the chambers'
    range (pneumatic backend, the pressure policy, as the experiments run it), 6 seeds x 120 trials, both
    with the success rule: the floor isotropic in the tip's motion against the floor isotropic in Theta.
    The worse via-point distance of the search mean, median over the seeds: measured 2.9 mm against
    24.8 mm (16 seeds: 4.4 against 30.0 mm at 100 trials, 2.0 against 21.6 mm at 150). Kinematic with q,
    against the policy-shaped floor, the difference depends on the install (2.0 against 4.9 mm on one,
    2.7 against 2.5 mm on another), so it is not asserted."""
    from stiffflop_mj.transfer.backends import make_backend
    from stiffflop_mj.transfer.refinement import run_refinement

    task, moved, arm = load_task(default_task_path("tip")), load_task(default_task_path("generalize_2")), ContinuumArm()
    backend = make_backend("pneumatic", arm, duration_s=task.duration_s)
    demo = record_demonstration(task, seed=0).demonstration
    worse = {}
    prepared = None  # what prepare learns does not depend on the floor's shape: learned once
    for shape in ("motion", "isotropic"):
        config = RefinementConfig(iterations=120, policy_space="pressure", floor_shape=shape, snapshots=0, final="mean")
        prepared = prepared or prepare(arm, task, demo, config, backend=backend)
        worse[shape] = [float(run_refinement(prepared, moved, config, seed, backend).final.via_point_distance_m.max())
                        for seed in range(6)]  # fmt: skip
    assert np.median(worse["motion"]) < 0.5 * np.median(worse["isotropic"]), worse
    assert np.median(worse["motion"]) < 0.05 * arm.length_m  # well on its way (the demo's: 59 mm = 40 %)


def test_pressure_policy_space(tip_prepared):
    """policy_space="pressure": the policy is fitted on scaled chamber pressures, decodes to the same
    arm configurations, and its scale makes a unit step move a segment tip by L0 (RMS) as in q / L0."""
    from stiffflop_mj.transfer.refinement import PolicyCoordinates, policy_trajectory

    task, arm, p_q = tip_prepared
    demo = record_demonstration(task, seed=0).demonstration
    p_u = prepare(arm, task, demo, RefinementConfig(policy_space="pressure"))
    coords = p_u.coords
    assert coords.space == "pressure" and p_q.coords.space == "q"
    np.testing.assert_array_equal(p_u.q_retarget, p_q.q_retarget)  # the same retarget
    np.testing.assert_allclose(coords.to_q(coords.from_q(p_u.q_retarget)), p_u.q_retarget, atol=1e-12)
    # unit-step scale, by finite differences of the decoded tip positions (independent of the code's own)
    y, h = coords.from_q(p_u.q_retarget), 1e-5
    sq = [np.sum(((coords.to_q(y + h * e) - coords.to_q(y - h * e)) / (2 * h * arm.rest_length_m)) ** 2, -1)
          for e in np.eye(arm.dof)]  # fmt: skip
    assert np.sqrt(np.mean(sq)) == pytest.approx(1.0, rel=1e-4)
    # the initial policy follows the retarget about as well in either space (measured: mean tip error
    # 4.0 mm over q, 5.9 mm over pressures)
    err = {name: np.linalg.norm(arm.forward(policy_trajectory(pp, pp.policy0))[0] - arm.forward(pp.q_retarget)[0],
                                axis=1).mean() for name, pp in (("q", p_q), ("pressure", p_u))}  # fmt: skip
    assert err["pressure"] < 2.0 * err["q"]
    with pytest.raises(ValueError, match="policy_space"):
        RefinementConfig(policy_space="torque")
    with pytest.raises(ValueError, match="policy_space"):
        PolicyCoordinates.make("torque", arm, p_q.q_retarget)
