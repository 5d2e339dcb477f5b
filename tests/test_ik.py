"""IK, trajectory tracking and nullspace tasks."""

import numpy as np
import pytest

from stiffflop_mj.ik import IKDidNotConverge, PointTask, TipTask, TrocarTask, solve_position, track
from stiffflop_mj.kinematics import ContinuumArm, link_tip


def random_feasible(rng, arm, n, bend=0.8):
    L = arm.rest_length_m * (1 + arm.max_elongation * rng.random((n, arm.n_links)))
    beta = bend * arm.max_bend_rad * rng.random((n, arm.n_links)) + 1e-9
    alpha = rng.uniform(-np.pi, np.pi, (n, arm.n_links))
    return link_tip(L / beta, alpha, beta).reshape(n, -1)


@pytest.mark.parametrize("K", [2, 3])
def test_random_reachable_targets(K):
    rng = np.random.default_rng(K)
    arm = ContinuumArm(n_links=K)
    for q_true in random_feasible(rng, arm, 8):
        target = arm.forward(q_true)[0]
        q = solve_position(arm, target)
        assert np.linalg.norm(arm.forward(q)[0] - target) < 1e-6
        assert arm.feasible(q)


def test_point_and_direction_targets():
    rng = np.random.default_rng(11)
    arm = ContinuumArm()
    q_true = random_feasible(rng, arm, 1)[0]
    y, R = arm.forward(q_true)
    q = solve_position(arm, y, direction=R[:, 2])
    W = arm.task(q, R[:, 2])
    assert np.linalg.norm(W[:3] - y) < 1e-6 and np.linalg.norm(W[3:]) < 1e-6
    mid = arm.point(q_true, 1.5)
    q = solve_position(arm, mid, s=1.5)
    assert np.linalg.norm(arm.point(q, 1.5) - mid) < 1e-6


def test_unreachable_target_raises():
    arm = ContinuumArm()
    with pytest.raises(IKDidNotConverge) as info:
        solve_position(arm, [0.0, 0.0, 0.5], n_restarts=1)  # beyond 1.8 x 0.15 m
    assert info.value.residual_m > 0.2
    assert info.value.iters > 0


def test_solve_position_bad_input():
    arm = ContinuumArm()
    with pytest.raises(ValueError, match="target"):
        solve_position(arm, [0.0, np.nan, 0.1])
    with pytest.raises(ValueError, match="target"):
        solve_position(arm, [0.0, 0.1])
    with pytest.raises(ValueError, match="s: must lie"):
        solve_position(arm, [0.0, 0.0, 0.1], s=4.0)


def test_tip_circle_tracking():
    arm = ContinuumArm()
    th = np.linspace(0, 2 * np.pi, 150)
    circle = np.stack([0.03 * np.cos(th), 0.03 * np.sin(th), np.full_like(th, 0.14)], -1)
    q0 = solve_position(arm, circle[0], direction=[0, 0, 1])
    res = track(arm, q0, [TipTask(circle, directions=[0, 0, 1])])
    tip = arm.forward(res.q)[0]
    assert np.abs(np.linalg.norm(tip - circle, axis=-1)).max() < 1e-4 * arm.length_m
    assert np.abs(arm.task(res.q, [0, 0, 1])[:, 3:]).max() < 1e-4
    assert arm.feasible(res.q).all()


def test_nullspace_midpoint_does_not_move_tip():
    arm = ContinuumArm()
    q0 = solve_position(arm, [0.02, 0.01, 0.15])
    tip = np.tile(arm.forward(q0)[0], (60, 1))
    m0 = arm.point(q0, 1.5)
    goal = m0 + np.linspace(0, 1, 60)[:, None] * np.array([0.012, -0.008, 0.0])
    res = track(arm, q0, [TipTask(tip), PointTask(1.5, goal)])
    assert np.abs(arm.forward(res.q)[0] - tip).max() < 1e-6
    moved = np.linalg.norm(arm.point(res.q[-1], 1.5) - m0)
    assert moved > 0.01  # measurable: > 1 cm
    assert arm.feasible(res.q).all()


def test_trocar_holds_while_tip_moves():
    arm = ContinuumArm(with_base=True)
    q0 = arm.rest_q()
    q0[5] = -0.04  # base 4 cm behind the port at the origin: the port sits on the first link
    q0[6:] = solve_position(ContinuumArm(), [0.02, 0.0, 0.14])
    port = np.zeros(3)
    tip0 = arm.forward(q0)[0]
    th = np.linspace(0, 2 * np.pi, 80)
    path = tip0 + np.stack([0.01 * (np.cos(th) - 1), 0.01 * np.sin(th), 0.005 * np.sin(th)], -1)
    task = TrocarTask(port)
    res = track(arm, q0, [task, TipTask(path)])
    dist = [np.linalg.norm(arm.point(q, task.nearest_s(arm, q)) - port) for q in res.q]
    assert max(dist) < 1e-4
    assert np.abs(arm.forward(res.q)[0] - path).max() < 1e-4
    assert arm.feasible(res.q).all()


def test_limits_respected_when_target_pulls_outside():
    arm = ContinuumArm()
    q0 = arm.rest_q()
    far = np.linspace([0, 0, 0.15], [0, 0, 0.4], 40)  # asks for more than +80 %
    res = track(arm, q0, [TipTask(far)])
    assert arm.feasible(res.q).all()
    # pulled to the +80 % limit, kept a small buffer (1e-3 L0) inside it
    np.testing.assert_allclose(arm.lengths(res.q[-1]), 0.09, atol=2e-3 * arm.rest_length_m)


def test_track_bad_input():
    arm = ContinuumArm()
    with pytest.raises(ValueError, match="share one number"):
        track(arm, arm.rest_q(), [TipTask(np.zeros((5, 3)) + 0.1), PointTask(1.5, np.zeros((6, 3)))])
    with pytest.raises(ValueError, match="q0"):
        track(arm, np.zeros(5), [TipTask(np.zeros((5, 3)) + 0.1)])
    with pytest.raises(ValueError, match="positions"):
        TipTask(np.full((4, 3), np.nan))


@pytest.mark.parametrize("hold_limits", [False, True])
def test_solve_trajectory_batched_matches_priorities(hold_limits):
    """Tip first, mid-point in its nullspace, every sample at once; feasible; tip unaffected by the mid task."""
    from stiffflop_mj.ik import solve_trajectory

    arm = ContinuumArm()
    T = 40
    t = np.linspace(0, 1, T)
    tip = np.stack([0.02 * np.sin(2 * np.pi * t), 0.03 + 0 * t, 0.16 + 0 * t], -1)
    q0 = solve_position(arm, tip[0])
    ref = track(arm, q0, [TipTask(tip)]).q
    mid = arm.point(ref, 1.5) + np.stack([0.006 * np.sin(np.pi * t), 0.004 * t, 0 * t], -1)
    res = solve_trajectory(arm, ref, tip, points=[(1.5, mid)], iters=10, hold_limits=hold_limits)
    assert arm.feasible(res.q).all()
    np.testing.assert_allclose(res.errors[:, 0], np.linalg.norm(arm.forward(res.q)[0] - tip, axis=-1))
    assert res.errors[:, 0].max() < 1e-5  # the tip holds (10 um)
    moved = np.linalg.norm(arm.point(res.q, 1.5) - arm.point(ref, 1.5), axis=-1)
    assert moved.max() > 0.004  # the mid-point followed its own path
    assert res.errors[:, 1].max() < 0.5 * np.linalg.norm(mid - arm.point(ref, 1.5), axis=-1).max()
    with pytest.raises(ValueError, match="tip_m"):
        solve_trajectory(arm, ref, tip[:-1])
