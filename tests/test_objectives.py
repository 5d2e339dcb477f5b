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
    sphere_clearance_m,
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
    body[2, 2] = [0.0, 0.03, 0.05]  # step 2: the last segment points radially at the centre ...
    body[2, 3] = [0.0, 0.0095, 0.05]  # ... its tip 9.5 mm from the centre, inside
    np.testing.assert_array_equal(sphere_avoidance(body, center, radius, body_radius_m=0.0), [1.0, 0.0, 0.0])
    body[2, 3] = [0.0, 0.0105, 0.05]  # 10.5 mm: outside for a thin body ...
    np.testing.assert_array_equal(sphere_avoidance(body, center, radius, body_radius_m=0.0), [1.0, 0.0, 1.0])
    # ... and in contact for a body 1 mm thick (the tip's ball reaches 9.5 mm from the centre)
    np.testing.assert_array_equal(sphere_avoidance(body, center, radius, body_radius_m=0.001), [1.0, 0.0, 0.0])


def _capsule_sphere_gap(a, b, r_body, c, r_sphere):
    """Independent closed form for a straight capsule (axis a -> b) and a sphere: in the frame where the
    axis is the z-axis from 0 to L, the centre at radial distance rho and height h; the axis point nearest
    the centre is at height clip(h, 0, L), so the gap is hypot(rho, h - clip(h, 0, L)) - r_body - r_sphere."""
    a, b, c = map(np.asarray, (a, b, c))
    L = np.linalg.norm(b - a)
    e = (b - a) / L
    h = float(np.dot(c - a, e))
    rho = float(np.linalg.norm((c - a) - h * e))
    return np.hypot(rho, h - min(max(h, 0.0), L)) - r_body - r_sphere


def test_sphere_clearance_is_the_capsule_sphere_closed_form():
    rng = np.random.default_rng(3)
    for _ in range(200):
        a, b, c = rng.normal(size=(3, 3)) * 0.05
        r_body, r_sphere = rng.uniform(0.0, 0.02), rng.uniform(0.005, 0.03)
        gap = sphere_clearance_m(np.array([[a, b]]), c, r_sphere, body_radius_m=r_body)[0]
        assert gap == pytest.approx(_capsule_sphere_gap(a, b, r_body, c, r_sphere), abs=1e-12)


def test_sphere_clearance_of_a_polyline_is_its_nearest_segment():
    """A curved backbone (a quarter circle, 40 samples): the closed form on every segment, minimised, and a
    brute-force check with 20000 points along the polyline."""
    s = np.linspace(0.0, np.pi / 2, 40)
    body = 0.1 * np.column_stack([1 - np.cos(s), np.zeros_like(s), np.sin(s)])
    center, r_sphere, r_body = np.array([0.05, 0.03, 0.05]), 0.01, 0.016
    segments = zip(body[:-1], body[1:], strict=True)
    expected = min(_capsule_sphere_gap(p, q, r_body, center, r_sphere) for p, q in segments)
    got = sphere_clearance_m(body[None], center, r_sphere, body_radius_m=r_body)[0]
    assert got == pytest.approx(expected, abs=1e-12)
    u = np.linspace(0.0, 1.0, 20000)[:, None, None]
    dense = (body[:-1] + u * (body[1:] - body[:-1])).reshape(-1, 3)
    brute = np.linalg.norm(dense - center, axis=1).min() - r_sphere - r_body
    assert got == pytest.approx(brute, abs=1e-6)


def test_a_backbone_crossing_the_sphere_between_two_samples_is_in_contact():
    """Two samples 10 cm either side of a 1 cm sphere: both far outside, the segment between them through
    the centre. Judged on the samples the body would be clear; on the backbone it is in contact."""
    body = np.array([[[-0.1, 0.0, 0.05], [0.1, 0.0, 0.05]]])
    center, radius = np.array([0.0, 0.0, 0.05]), 0.01
    assert not inside_sphere(body, center, radius).any()
    assert sphere_clearance_m(body, center, radius, body_radius_m=0.0)[0] == pytest.approx(-radius)
    assert sphere_avoidance(body, center, radius, body_radius_m=0.0)[0] == 0.0
    # 5 mm beside the sphere's surface: clear for a 4 mm body, in contact for a 6 mm one
    side = body + [0.0, 0.015, 0.0]
    assert sphere_avoidance(side, center, radius, body_radius_m=0.004)[0] == 1.0
    assert sphere_avoidance(side, center, radius, body_radius_m=0.006)[0] == 0.0


def test_sphere_clearance_refuses_bad_input():
    with pytest.raises(ValueError, match="body"):
        sphere_clearance_m(np.zeros((3, 3)), [0, 0, 0], 1.0, body_radius_m=0.0)
    with pytest.raises(ValueError, match="body_radius_m"):
        sphere_clearance_m(np.zeros((2, 3, 3)), [0, 0, 0], 1.0, body_radius_m=-0.1)


def test_candidate_order_and_return():
    task = make_task()
    assert candidate_names(task) == ["via1", "via2", "irrelevant1", "sphere"]
    path = np.tile([0.05, 0.0, 0.1], (5, 1))
    body = np.tile(np.array([[0.0, 0.0, 0.0], [0.05, 0.0, 0.1]]), (5, 1, 1))
    r = candidate_rewards(task, path, body, body_radius_m=0.0)
    assert r.shape == (5, 4)
    np.testing.assert_allclose(r[:, 0], 1.0)
    np.testing.assert_allclose(r[:, -1], 1.0)
    mask = np.zeros((5, 4))
    mask[:, 0] = 0.5
    mask[:, 3] = 1.0
    assert masked_return(mask, r) == pytest.approx(5 * 0.5 + 5 * 1.0)
    ev = evaluate_motion(task, mask, path, body, body_radius_m=0.0)
    assert ev.violation_steps == 0
    np.testing.assert_allclose(ev.via_point_distance_m, [0.0, np.hypot(0.05, 0.05)])
    assert ev.succeeded(1.0) is False  # via2 is 7 cm away
    assert ev.succeeded(10.0) is True


def test_mask_shape_mismatch():
    with pytest.raises(ValueError, match="same shape"):
        masked_return(np.zeros((3, 2)), np.zeros((3, 3)))
    with pytest.raises(ValueError, match="body"):
        sphere_avoidance(np.zeros((3, 3)), [0, 0, 0], 1.0, body_radius_m=0.0)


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
    ev = evaluate_motion(task, np.ones((T, 4)), path, body, body_radius_m=0.0)
    assert ev.succeeded(1.0) and not ev.succeeded(0.5)
    inside = body.copy()
    inside[2, 0] = task.sphere_center_m  # one time step inside the sphere
    assert not evaluate_motion(task, np.ones((T, 4)), path, inside, body_radius_m=0.0).succeeded(1.0)


def test_bad_geometry_is_refused_naming_the_argument() -> None:
    body = np.zeros((4, 3, 3))
    body[..., 2] = [0.0, 0.05, 0.1]
    c = [0.05, 0.0, 0.05]
    cases = [(lambda: sphere_avoidance(body, c, -0.01, body_radius_m=0.016), "radius_m: must be a finite"),
             (lambda: sphere_avoidance(body, c, float("nan"), body_radius_m=0.016), "radius_m"),
             (lambda: sphere_avoidance(body, [0.0, 0.0], 0.01, body_radius_m=0.016), "center_m: expected a finite"),
             (lambda: sphere_avoidance(body, c, 0.01, body_radius_m="a"), "body_radius_m: must be a finite"),
             (lambda: sphere_avoidance(np.full((4, 3, 3), np.nan), c, 0.01, body_radius_m=0.016), "body: contains"),
             (lambda: via_point_rewards(body[:, 0], [[0, 0, 0.1]], -1000.0), "alpha_per_m: must be a finite"),
             (lambda: via_point_rewards(body[:, 0], [0, 0, 0, 1, 1, 1], 60.0), r"via_points: expected shape \(J, 3\)"),
             (lambda: inside_sphere([[np.nan, 0.0, 0.0]], c, 0.01), "points: expected finite points"),
             (lambda: inside_sphere(body[:, 0], c, -0.01), "radius_m: must be a finite")]
    for call, message in cases:
        with pytest.raises(ValueError, match=message):
            call()
    np.testing.assert_array_equal(via_point_rewards(body[:, 0], [0.0, 0.0, 0.1], 60.0),
                                  via_point_rewards(body[:, 0], [[0.0, 0.0, 0.1]], 60.0))  # one point as (3,)
