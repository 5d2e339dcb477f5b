"""The adapted start (transfer.adapt) and the paper's method by name (--method paper)."""

import numpy as np
import pytest

from stiffflop_mj.experiments.settings import PAPER_METHOD, build_settings
from stiffflop_mj.kinematics.arm import ContinuumArm
from stiffflop_mj.transfer.adapt import adapt_prepared, displaced_path, mask_phases, start_displacement
from stiffflop_mj.transfer.backends import KinematicBackend
from stiffflop_mj.transfer.demonstrator import record_demonstration
from stiffflop_mj.transfer.objectives import sphere_clearance_m
from stiffflop_mj.transfer.refinement import RefinementConfig, evaluate_policy, initial_policy, prepare
from stiffflop_mj.transfer.retarget import retarget
from stiffflop_mj.transfer.task import default_task_path, load_task


def test_mask_phases_recover_a_gaussian_activation():
    t = np.linspace(0.0, 1.0, 401)
    mask = np.column_stack([0.2 + 0.7 * np.exp(-0.5 * ((t - 0.3) / 0.05) ** 2),
                            np.exp(-0.5 * ((t - 0.7) / 0.1) ** 2)])  # fmt: skip
    peaks, widths = mask_phases(mask, t, 2)
    np.testing.assert_allclose(peaks, [0.3, 0.7], atol=1e-12)
    np.testing.assert_allclose(widths, [0.05, 0.1], rtol=0.02)  # the half-maximum width on a 1/400 grid


def test_start_displacement_is_the_move_at_each_phase_and_zero_at_the_ends():
    t = np.linspace(0.0, 1.0, 101)
    moves = np.array([[0.01, -0.02, 0.0], [0.0, 0.015, 0.005]])
    d = start_displacement(t, np.array([0.3, 0.6]), np.array([0.08, 0.1]), moves)
    np.testing.assert_allclose(d[[30, 60]], moves, atol=1e-12)
    np.testing.assert_allclose(d[[0, -1]], 0.0, atol=1e-12)
    assert np.all(np.abs(np.diff(d, axis=0)) < 0.005)  # smooth: no jump between samples


@pytest.fixture(scope="module")
def tip_and_variant():
    task = load_task(default_task_path("tip"))
    variant = load_task(default_task_path("generalize_2"))
    demo = record_demonstration(task, seed=0).demonstration
    config = RefinementConfig(iterations=0)
    prepared = prepare(ContinuumArm(), task, demo, config)
    return task, variant, config, prepared


def test_on_the_demonstrations_own_task_the_start_passes_where_the_demonstration_missed(tip_and_variant):
    """The tip task itself: the displaced path is on each via-point at its mask's peak (the demonstration
    missed them by 10+ mm), and the adapted start, refitted by the GMM, passes them closer than the paper's
    start and scores higher."""
    task, _, config, prepared = tip_and_variant
    peaks, _ = mask_phases(prepared.mask, prepared.t_norm, len(task.via_points_m))
    path = displaced_path(prepared, task)
    at_peaks = np.array([[np.interp(p, prepared.t_norm, path[:, d]) for d in range(3)] for p in peaks])
    np.testing.assert_allclose(at_peaks, task.via_points_m, atol=1e-9)
    backend = KinematicBackend(prepared.arm, n_per_link=config.n_per_link)
    plain = evaluate_policy(prepared, task, prepared.policy0, backend, config)[0]
    adapted = adapt_prepared(prepared, task, config)
    moved = evaluate_policy(adapted, task, adapted.policy0, backend, config)[0]
    assert np.all(plain.via_point_distance_m > 0.010)  # seed 0: [11.6, 16.6] mm -> [6.9, 6.6] mm
    assert np.all(moved.via_point_distance_m < 0.75 * plain.via_point_distance_m)
    assert moved.ret > plain.ret + 10.0 and moved.violation_steps <= plain.violation_steps  # 82.2 -> 103.2
    np.testing.assert_array_equal(adapted.mask, prepared.mask)
    assert adapted.task is task and adapted is not prepared


def test_the_adapted_start_passes_the_moved_via_points(tip_and_variant):
    """generalize_2's via-points moved 17-51 mm: the demonstration's start passes them 10+ mm away; the
    adapted one, at the kinematic model, within a third of that at each via-point."""
    _, variant, config, prepared = tip_and_variant
    backend = KinematicBackend(prepared.arm, n_per_link=config.n_per_link)
    plain = evaluate_policy(prepared, variant, prepared.policy0, backend, config)[0]
    adapted = adapt_prepared(prepared, variant, config)
    moved = evaluate_policy(adapted, variant, adapted.policy0, backend, config)[0]
    assert np.all(plain.via_point_distance_m > 0.010)
    assert np.all(moved.via_point_distance_m < plain.via_point_distance_m / 3)
    np.testing.assert_array_equal(adapted.mask, prepared.mask)  # the mask is the demonstration's
    assert adapted.task is variant and moved.ret > plain.ret


def test_the_adapted_start_is_its_motion_at_the_via_points_peaks(tip_and_variant):
    """The adapted policy's GMR equals the motion it was fitted to at each via-point's mask peak, so its
    tip is on the via-point there (the retarget tracks the displaced path); EM alone, from the same motion
    and draws, leaves it millimetres away."""
    from stiffflop_mj.transfer.refinement import fit_policy, policy_trajectory

    _, variant, config, prepared = tip_and_variant
    adapted = adapt_prepared(prepared, variant, config)
    peaks, _ = mask_phases(prepared.mask, prepared.t_norm, len(variant.via_points_m))
    idx = [int(np.argmin(np.abs(prepared.t_norm - p))) for p in peaks]
    motion = policy_trajectory(adapted, adapted.policy0)
    np.testing.assert_allclose(motion[idx], adapted.q_retarget[idx], atol=1e-9)
    arm = prepared.arm
    tip = arm.forward(motion[idx])[0]
    assert np.linalg.norm(tip - variant.via_points_m, axis=1).max() < 2e-4
    outputs = adapted.coords.from_q(adapted.q_retarget)
    em = fit_policy(prepared.t_norm, outputs, config, np.random.default_rng([0, 1]))
    em_tip = arm.forward(adapted.coords.to_q(em.predict(prepared.t_norm))[idx])[0]
    assert np.linalg.norm(em_tip - variant.via_points_m, axis=1).max() > 1e-3


def _surface_gap(arm: ContinuumArm, q: np.ndarray, task) -> np.ndarray:
    return sphere_clearance_m(arm.backbone(q), task.sphere_center_m, task.sphere_radius_m, body_radius_m=arm.radius_m)


def test_the_adapted_start_keeps_the_body_off_the_sphere(tip_and_variant):
    """generalize_3's via-points put the displaced demonstration's body through the sphere (its surface
    20+ mm into it); the adapted start holds the body's surface off the sphere at every sample (judged on the
    continuous backbone) and its policy touches the sphere on fewer steps. Where the body
    stays clear (generalize_1 at this seed), the start is the plain retarget."""
    _, _, config, prepared = tip_and_variant
    arm = prepared.arm
    backend = KinematicBackend(arm, n_per_link=config.n_per_link)
    g3 = load_task(default_task_path("generalize_3"))
    path = displaced_path(prepared, g3)
    plain_q = retarget(arm, path)[0]
    assert _surface_gap(arm, plain_q, g3).min() < -0.02
    kept = adapt_prepared(prepared, g3, config)
    assert _surface_gap(arm, kept.q_retarget, g3).min() >= 0.0
    plain_policy = initial_policy(arm, g3, path, config, np.random.default_rng([0, 1]))[3]
    plain_start = evaluate_policy(prepared, g3, plain_policy, backend, config)[0]
    kept_start = evaluate_policy(kept, g3, kept.policy0, backend, config)[0]
    assert kept_start.violation_steps < plain_start.violation_steps  # experiments/start_clearance.py prints both
    assert kept_start.violation_steps == 0  # the refit is checked too: its margin widened until it clears
    assert kept_start.ret > plain_start.ret + 5.0  # the learned return sees it
    g1 = load_task(default_task_path("generalize_1"))
    clear_q = retarget(arm, displaced_path(prepared, g1))[0]
    assert _surface_gap(arm, clear_q, g1).min() > 0.005
    np.testing.assert_array_equal(adapt_prepared(prepared, g1, config).q_retarget, clear_q)


def test_method_paper_is_eq3_as_written():
    s = build_settings("tip", method="paper", backend="kinematic", runs=1, iterations=1)
    for name, value in PAPER_METHOD.items():
        assert getattr(s, name) == value
    r = s.refinement()
    assert (r.credit, r.floor, r.floor_shape, r.policy_space, r.exploration, r.final) == (
        "episode", "fixed", "isotropic", "q", "isotropic", "mean")
    assert r.explore_time and r.n_best == 5
    default = build_settings("tip", backend="kinematic", runs=1, iterations=1)
    assert (default.credit, default.init, default.refinement().explore_time) == ("phase", "adapt", False)
    assert default.refinement().final == "best"
    assert build_settings("midpoint", backend="kinematic", runs=1, iterations=1).refinement().final == "mean"
    with pytest.raises(ValueError, match="--method paper sets --credit episode"):
        build_settings("tip", method="paper", credit="phase", backend="kinematic")
    with pytest.raises(ValueError, match="--method paper sets --final mean"):
        build_settings("tip", method="paper", final="best", backend="kinematic")
    with pytest.raises(ValueError, match="--final"):
        build_settings("tip", final="last", backend="kinematic")
    with pytest.raises(ValueError, match="--init"):
        build_settings("tip", init="warm", backend="kinematic")
