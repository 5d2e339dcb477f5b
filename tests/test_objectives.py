"""Candidate objectives (Eq. 7), sphere avoidance and the masked return (Eq. 3)."""

import numpy as np
import pytest

from stiffflop_mj.transfer.objectives import (
    SUCCESS_TOLERANCE,
    candidate_names,
    candidate_rewards,
    evaluate_motion,
    inside_sphere,
    masked_return,
    sphere_avoidance,
    succeeded,
    via_point_rewards,
)
from stiffflop_mj.transfer.task import Task


def make_task(**kw):
    base = dict(
        via_points_m=[[0.05, 0.0, 0.1], [0.0, 0.05, 0.1]],
        irrelevant_m=[[-0.05, -0.05, 0.1]],
        sphere_center_m=[0.0, 0.0, 0.05],
        sphere_radius_m=0.01,
        alpha_per_m=50.0,
        duration_s=1.0,
        steps=5,
    )
    base.update(kw)
    return Task(**base)


def test_via_point_reward_is_eq7():
    p = np.array([[0.0, 0.0, 0.0], [0.03, 0.04, 0.0]])
    r = via_point_rewards(p, [[0.0, 0.0, 0.0], [0.03, 0.0, 0.0]], 10.0)
    np.testing.assert_allclose(r, [[1.0, np.exp(-0.3)], [np.exp(-0.5), np.exp(-0.4)]])


def test_sphere_avoidance_any_body_point():
    center, radius = np.array([0.0, 0.0, 0.05]), 0.01
    body = np.zeros((3, 4, 3))
    body[:, :, 0] = 0.02  # every point 2 cm off the axis: outside
    body[:, :, 2] = [0.0, 0.02, 0.04, 0.06]
    body[1, 2] = [0.0, 0.0, 0.055]  # step 1: one point inside
    body[2, 3] = [0.0, 0.0095, 0.05]  # step 2: 9.5 mm from the centre, inside
    np.testing.assert_array_equal(sphere_avoidance(body, center, radius), [1.0, 0.0, 0.0])
    body[2, 3] = [0.0, 0.0105, 0.05]  # 10.5 mm: outside
    np.testing.assert_array_equal(sphere_avoidance(body, center, radius), [1.0, 0.0, 1.0])


def test_candidate_order_and_return():
    task = make_task()
    assert candidate_names(task) == ["via1", "via2", "irrelevant1", "sphere"]
    path = np.tile([0.05, 0.0, 0.1], (5, 1))
    body = np.tile(np.array([[0.0, 0.0, 0.0], [0.05, 0.0, 0.1]]), (5, 1, 1))
    r = candidate_rewards(task, path, body)
    assert r.shape == (5, 4)
    np.testing.assert_allclose(r[:, 0], 1.0)
    np.testing.assert_allclose(r[:, -1], 1.0)
    mask = np.zeros((5, 4))
    mask[:, 0] = 0.5
    mask[:, 3] = 1.0
    assert masked_return(mask, r) == pytest.approx(5 * 0.5 + 5 * 1.0)
    ev = evaluate_motion(task, mask, path, body)
    assert ev.violation_steps == 0
    np.testing.assert_allclose(ev.via_point_distance_m, [0.0, np.hypot(0.05, 0.05)])
    assert ev.succeeded(1.0) is False  # via2 is 7 cm away
    assert ev.succeeded(10.0) is True


def test_mask_shape_mismatch():
    with pytest.raises(ValueError, match="same shape"):
        masked_return(np.zeros((3, 2)), np.zeros((3, 3)))
    with pytest.raises(ValueError, match="body"):
        sphere_avoidance(np.zeros((3, 3)), [0, 0, 0], 1.0)


def test_inside_sphere_is_strict():
    center, radius = np.array([0.0, 0.0, 0.5]), 0.25
    points = np.array([[0.0, 0.0, 0.5], [0.0, 0.0, 0.75], [0.0, 0.0, 0.7499], [0.3, 0.0, 0.5]])
    np.testing.assert_array_equal(inside_sphere(points, center, radius), [True, False, True, False])
    assert inside_sphere(points.reshape(2, 2, 3), center, radius).shape == (2, 2)  # batched over leading axes


def test_success_rule_batched_and_on_an_evaluation():
    L = 0.15
    tol = SUCCESS_TOLERANCE * L  # 3 mm
    d = np.array([[0.001, 0.003], [0.001, 0.0031], [0.0, 0.0], [0.002, 0.001]])  # (runs, via-points) [m]
    violations = np.array([0, 0, 1, 0])
    np.testing.assert_array_equal(succeeded(d, violations, L), [True, False, False, True])
    np.testing.assert_array_equal(succeeded(d, violations, L, tolerance=0.03), [True, True, False, True])
    assert tol == pytest.approx(0.003)
    with pytest.raises(ValueError, match="via_point_distance_m"):
        succeeded(d, violations[:3], L)
    task = make_task()
    T = task.steps
    path = np.tile(task.via_points_m[0], (T, 1))
    path[-1] = task.via_points_m[1] + [0.0, 0.0, 0.9 * SUCCESS_TOLERANCE]  # 0.9 tolerance x 1 m away
    body = path[:, None, :]
    ev = evaluate_motion(task, np.ones((T, 4)), path, body)
    assert ev.succeeded(1.0) and not ev.succeeded(0.5)
    inside = body.copy()
    inside[2, 0] = task.sphere_center_m  # one time step inside the sphere
    assert not evaluate_motion(task, np.ones((T, 4)), path, inside).succeeded(1.0)
