"""IK, trajectory tracking and nullspace tasks."""

import numpy as np
import pytest

from stiffflop_mj.kinematics.arm import ContinuumArm
from stiffflop_mj.kinematics.ik import IKDidNotConverge, rest_budget, solve_position, track
from stiffflop_mj.kinematics.link import link_params, link_tip
from stiffflop_mj.kinematics.tasks import KeepOutTask, PointTask, TipTask, TrocarTask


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
    with pytest.raises(ValueError, match="max_iters: must be an integer >= 1, got 2.5"):
        solve_position(arm, [0.03, 0.02, 0.13], max_iters=2.5, n_restarts=0)  # scipy would never stop
    with pytest.raises(ValueError, match=r"target: expected one point \(3,\), got shape \(2, 3\)"):
        solve_position(arm, [[0.03, 0.02, 0.13]] * 2)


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
    th = np.linspace(0, 2 * np.pi, 40)
    path = tip0 + np.stack([0.01 * (np.cos(th) - 1), 0.01 * np.sin(th), 0.005 * np.sin(th)], -1)
    task = TrocarTask(port)
    res = track(arm, q0, [task, TipTask(path)])
    dist = [np.linalg.norm(arm.point(q, task.nearest_s(arm, q)) - port) for q in res.q]
    assert max(dist) < 1e-4
    assert np.abs(arm.forward(res.q)[0] - path).max() < 1e-4
    assert arm.feasible(res.q).all()


def _ball_clearance(arm: ContinuumArm, q: np.ndarray, center: np.ndarray, radius: float) -> np.ndarray:
    """Oracle: distance of the densely sampled backbone (400 points per link) from a ball, per sample."""
    pts = arm.backbone(q, 400)
    return np.linalg.norm(pts - center, axis=-1).min(axis=-1) - radius


def test_keep_out_holds_the_backbone_off_a_ball_while_the_tip_tracks():
    arm = ContinuumArm()
    th = np.linspace(0, 2 * np.pi, 80)
    circle = np.stack([0.03 * np.cos(th), 0.03 * np.sin(th), np.full_like(th, 0.14)], -1)
    q0 = solve_position(arm, circle[0], direction=[0, 0, 1])
    plain = track(arm, q0, [TipTask(circle)]).q
    center, radius = arm.point(plain[40], 2.0), 0.012  # the free motion runs through the ball's centre
    assert _ball_clearance(arm, plain, center, radius).min() < -0.011
    assert _ball_clearance(arm, plain[:1], center, radius)[0] > 0.01  # it starts well clear of it
    keep = KeepOutTask(center, radius, margin_m=0.002, zone_m=0.004)
    held = track(arm, q0, [keep, TipTask(circle)]).q
    gap = _ball_clearance(arm, held, center, radius)
    assert gap.min() > 0.002 - 2e-4  # the margin, to the first order of one correction
    assert np.abs(gap - [keep.clearance_m(arm, q) for q in held]).max() < 1e-6
    assert np.linalg.norm(arm.forward(held)[0] - circle, axis=-1).max() < 1e-4 * arm.length_m
    assert arm.feasible(held).all()


def test_keep_out_row_is_the_clearance_gradient_inside_its_zone_and_zero_outside():
    arm = ContinuumArm()
    q = solve_position(arm, [0.03, -0.02, 0.13])
    p, t = arm.point(q, 1.7), arm.point(q, 1.7 + 1e-3) - arm.point(q, 1.7 - 1e-3)
    side = np.cross(t, [0.0, 0.0, 1.0])
    center = p + 0.015 * side / np.linalg.norm(side)  # 15 mm beside the backbone at s = 1.7
    keep = KeepOutTask(center, 0.0135, margin_m=0.001, zone_m=0.003)
    assert keep.clearance_m(arm, q) == pytest.approx(0.0015, abs=1e-6)
    assert keep.clearance_m(arm, q) == pytest.approx(_ball_clearance(arm, q[None], center, 0.0135)[0], abs=1e-7)
    e, J = keep.error_jacobian(arm, q, 0)
    assert e[0] == pytest.approx(0.0, abs=1e-12)  # beyond the margin, within the zone: held, not pushed
    h, eye = 1e-7, np.eye(arm.dof)
    fd = [(keep.clearance_m(arm, q + h * eye[i]) - keep.clearance_m(arm, q - h * eye[i])) / (2 * h)
          for i in range(arm.dof)]  # fmt: skip
    np.testing.assert_allclose(J[0], fd, rtol=1e-4, atol=1e-6)
    inner = KeepOutTask(center, 0.0145, margin_m=0.002, zone_m=0.003)
    assert inner.error_jacobian(arm, q, 0)[0][0] == pytest.approx(0.0015, abs=1e-6)
    e, J = KeepOutTask(center, 0.005, margin_m=0.001, zone_m=0.003).error_jacobian(arm, q, 0)
    assert e.shape == (1,) and not e.any() and not J.any()  # out of its zone: nothing asked


def test_keep_out_moves_points_out_of_its_zone_radially():
    keep = KeepOutTask([0.01, 0.02, 0.1], 0.02, margin_m=0.001, zone_m=0.003)
    pts = np.array([[0.01, 0.02, 0.11], [0.01, 0.05, 0.1], [0.025, 0.02, 0.1], [0.01, 0.02, 0.1]])
    out = keep.outside(pts)
    np.testing.assert_allclose(out[0], [0.01, 0.02, 0.123], atol=1e-15)  # 10 mm from the centre -> 23 mm
    np.testing.assert_array_equal(out[1], pts[1])  # 30 mm away: beyond the zone, kept
    np.testing.assert_allclose(out[2], [0.033, 0.02, 0.1], atol=1e-15)
    np.testing.assert_array_equal(out[3], pts[3])  # the centre itself has no direction: kept


def test_keep_out_bad_input():
    with pytest.raises(ValueError, match="center_m"):
        KeepOutTask([0.0, np.nan, 0.1], 0.01)
    with pytest.raises(ValueError, match="radius_m"):
        KeepOutTask([0.0, 0.0, 0.1], -0.01)
    with pytest.raises(ValueError, match="zone_m"):
        KeepOutTask([0.0, 0.0, 0.1], 0.01, margin_m=0.003, zone_m=0.002)
    with pytest.raises(ValueError, match="KeepOutTask.n_search: must be an integer >= 1, got 2.5"):
        KeepOutTask([0.0, 0.0, 0.1], 0.01, n_search=2.5)
    with pytest.raises(ValueError, match="TrocarTask.n_search: must be an integer >= 1, got 0"):
        TrocarTask([0.0, 0.0, 0.02], n_search=0)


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
    path = [TipTask(np.zeros((5, 3)) + 0.1)]
    with pytest.raises(ValueError, match=r"q0: expected one configuration \(9,\)"):
        track(arm, np.tile(arm.rest_q(), (2, 1)), path)
    with pytest.raises(ValueError, match="max_step: must be a finite number > 0"):
        track(arm, arm.rest_q(), path, max_step=-1.0)
    with pytest.raises(ValueError, match="damping: must be a finite number >= 0"):
        track(arm, arm.rest_q(), path, damping=float("nan"))


@pytest.mark.parametrize("hold_limits", [False, True])
def test_solve_trajectory_batched_matches_priorities(hold_limits):
    """Tip first, mid-point in its nullspace, every sample at once; feasible; tip unaffected by the mid task."""
    from stiffflop_mj.kinematics.ik import solve_trajectory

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


def _box_limits(arm, upper_elongation_frac):
    """An oracle-checkable shape limit: the elongation of every link at most a fraction of L0, and the
    bend-x rotation at most 0.5 rad (rows of the identity on (Theta_x, Theta_y, dL / L0))."""
    from stiffflop_mj.kinematics.tasks import ShapeLimits

    A = np.diag([1.0, 1.0, 1.0 / arm.rest_length_m])
    return ShapeLimits(A, -0.5, upper_elongation_frac)


def test_shape_limits_margins_match_an_independent_computation():
    arm = ContinuumArm()
    rng = np.random.default_rng(3)
    Q = link_tip(rng.uniform(0.03, 0.2, 3), rng.uniform(-np.pi, np.pi, 3), rng.uniform(0.0, 1.0, 3))
    q = Q.reshape(-1)
    lim = _box_limits(arm, 0.3)
    _, alpha, beta = link_params(Q)
    L = arm.lengths(q)
    u = np.stack([-beta * np.sin(alpha), beta * np.cos(alpha), L / arm.rest_length_m - 1.0], -1)
    np.testing.assert_allclose(lim.values(arm, q), u, atol=1e-12)
    m = lim.margins(arm, q)
    np.testing.assert_allclose(m, np.concatenate([u + 0.5, 0.3 - u], -1) * arm.rest_length_m, atol=1e-12)
    assert bool(lim.contains(arm, q)) == bool(np.all(m >= 0))


def test_solve_trajectory_and_track_respect_shape_limits():
    """A tip path that needs +50 % length is kept within +30 % per link and as close as possible."""
    from stiffflop_mj.kinematics.ik import solve_trajectory

    arm = ContinuumArm()
    lim = _box_limits(arm, 0.3)
    T = 30
    tip = np.linspace([0.0, 0.0, 0.16], [0.0, 0.0, 0.225], T)
    ref = track(arm, solve_position(arm, tip[0]), [TipTask(tip)]).q
    assert not lim.contains(arm, ref).all()  # the unlimited solution leaves the box
    res = solve_trajectory(arm, ref, tip, iters=10, limits=lim)
    seq = track(arm, ref[0], [TipTask(tip)], limits=lim)
    for q in (res.q, seq.q):
        # (an unreachable tip pulls the bent links in the limits' nullspace: second-order creep < 1 %)
        assert lim.contains(arm, q, tol=0.01).all()
        reach = np.linalg.norm(arm.forward(q)[0], axis=-1)
        np.testing.assert_allclose(reach[-1], 3 * 1.3 * arm.rest_length_m, atol=2e-3)  # pulled to the bound
    ok = np.linalg.norm(tip, axis=-1) < 3 * 1.29 * arm.rest_length_m  # reachable samples stay exact
    assert res.errors[ok, 0].max() < 1e-5


def test_shape_limits_bad_input():
    from stiffflop_mj.kinematics.tasks import ShapeLimits

    with pytest.raises(ValueError, match="matrix"):
        ShapeLimits(np.ones((2, 2)), 0.0, 1.0)
    with pytest.raises(ValueError, match="lower < upper"):
        ShapeLimits(np.eye(3), 1.0, 0.0)
    with pytest.raises(ValueError, match="offset"):
        ShapeLimits(np.eye(3), 0.0, 1.0, offset=np.full((3, 3), np.nan))


def test_step_budget_gives_the_limits_their_share_first():
    rng = np.random.default_rng(4)
    a = rng.normal(size=(50, 9))
    a *= 0.5 / np.linalg.norm(a, axis=1, keepdims=True)  # the limits' part, within the budget
    b = rng.normal(size=(50, 9))
    b *= rng.uniform(0.05, 2.0, (50, 1)) / np.linalg.norm(b, axis=1, keepdims=True)
    f = rest_budget(a, b, 1.0)
    total = np.linalg.norm(a + f[:, None] * b, axis=-1)
    clipped = f < 1.0
    assert clipped.any() and (~clipped).any()
    np.testing.assert_allclose(total[clipped], 1.0, atol=1e-9)  # exactly the budget where cut
    assert np.all(total[~clipped] <= 1.0 + 1e-12) and np.all(f >= 0.0)
    assert rest_budget(np.zeros(3), np.zeros(3), 1.0) == 1.0


def _circle(arm: ContinuumArm, radius_m: float, samples: int = 60) -> tuple[np.ndarray, np.ndarray]:
    """A tip circle of ``radius_m`` at 0.14 m depth (samples, 3) and its sequentially tracked q (samples, 9)."""
    t = np.linspace(0.0, 1.0, samples)
    tip = np.stack([radius_m * np.sin(2 * np.pi * t), radius_m * np.cos(2 * np.pi * t), 0.14 + 0 * t], -1)
    return tip, track(arm, solve_position(arm, tip[0]), [TipTask(tip)]).q


def test_solve_within_limits_removes_the_jumps_of_switching_limits():
    """A tip path that runs into the shape limits: the batched solve alone lands neighbouring samples on
    distant solutions where the limits switch on; smoothing and re-solving keeps the tip exact, the
    motion without such jumps and the limits (nearly) held."""
    from stiffflop_mj.kinematics.ik import solve_trajectory, solve_within_limits

    arm = ContinuumArm()
    lim = _box_limits(arm, 0.3)
    tip, ref = _circle(arm, 0.08)
    assert not lim.contains(arm, ref).all()  # the circle needs more bend than the box allows
    raw = solve_trajectory(arm, ref, tip, iters=6, repair_tol_m=None, limits=lim).q
    smooth = solve_within_limits(arm, ref, tip, lambda q: lim, smoothing_samples=3.0)
    jump = lambda q: np.linalg.norm(np.diff(q, axis=0), axis=1).max()  # noqa: E731
    assert jump(raw) > 3 * jump(ref)  # limits switching on between samples make the raw solve jump
    assert jump(smooth) < 0.5 * jump(raw)
    assert np.linalg.norm(arm.forward(smooth)[0] - tip, axis=1).max() < 1e-4
    # the last, unlimited tip correction may leave a link slightly outside (0.1 of the box's units)
    assert lim.contains(arm, smooth, tol=0.1).all()
    np.testing.assert_array_equal(solve_within_limits(arm, ref, tip, lambda q: None), solve_trajectory(
        arm, ref, tip, iters=6, repair_tol_m=None).q)  # no limits: the plain batched solve
    with pytest.raises(ValueError, match="rounds"):
        solve_within_limits(arm, ref, tip, lambda q: lim, rounds=0)


def test_solve_within_limits_adds_rounds_until_settled():
    """With a ``settled`` test (here: every link within the box to 0.01 of its units) the solve adds
    rounds while the result fails it and stops once it passes, where the two rounds alone leave a link
    further out; a test that never passes stops at ``max_rounds``; one that passes at once changes nothing."""
    from stiffflop_mj.kinematics.ik import solve_within_limits

    arm = ContinuumArm()
    lim = _box_limits(arm, 0.3)
    tip, ref = _circle(arm, 0.07)
    outside = lambda q: float(-lim.margins(arm, q).min() / arm.rest_length_m)  # noqa: E731
    two = solve_within_limits(arm, ref, tip, lambda q: lim, smoothing_samples=3.0)
    calls: list[float] = []

    def held(q: np.ndarray) -> bool:
        calls.append(outside(q))
        return calls[-1] <= 0.01

    more = solve_within_limits(arm, ref, tip, lambda q: lim, smoothing_samples=3.0, settled=held, max_rounds=20)
    assert outside(two) > 0.01  # two rounds leave a link outside by more than the test allows
    assert len(calls) >= 2 and calls[0] == pytest.approx(outside(two))  # the first test sees the two rounds
    assert outside(more) <= 0.01 and calls[-1] == pytest.approx(outside(more))  # stopped once it passed
    assert all(c > 0.01 for c in calls[:-1])
    assert np.linalg.norm(arm.forward(more)[0] - tip, axis=1).max() < 1e-4  # the tip still exact
    never: list[int] = []
    solve_within_limits(arm, ref, tip, lambda q: lim, smoothing_samples=3.0,
                        settled=lambda q: never.append(1) is not None, max_rounds=6)  # fmt: skip
    assert len(never) == 2  # rounds 2, 4; a further pair would make 8 > 6
    at_once = solve_within_limits(arm, ref, tip, lambda q: lim, smoothing_samples=3.0, settled=lambda q: True)
    np.testing.assert_array_equal(at_once, two)
    with pytest.raises(ValueError, match="max_rounds"):
        solve_within_limits(arm, ref, tip, lambda q: lim, rounds=3, max_rounds=2, settled=held)
