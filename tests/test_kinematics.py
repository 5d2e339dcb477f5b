"""Constant-curvature kinematics against independent computations and finite differences."""

import math

import numpy as np
import pytest

from stiffflop_mj.kinematics.arm import ContinuumArm
from stiffflop_mj.kinematics.link import euler_to_matrix, link_params, link_point, link_rotation, link_tip


def random_links(rng, n, k, *, arm=None, beta_scale=1.0):
    arm = arm or ContinuumArm(n_links=k)
    L = arm.rest_length_m * (1 + arm.max_elongation * rng.random((n, k)))
    beta = beta_scale * arm.max_bend_rad * rng.random((n, k)) + 1e-300
    alpha = rng.uniform(-np.pi, np.pi, (n, k))
    return link_tip(L / beta, alpha, beta), L, alpha, beta


def fd_jacobian(f, q, h=1e-7):
    cols = []
    for k in range(q.shape[-1]):
        e = np.zeros_like(q)
        e[..., k] = h
        cols.append((f(q + e) - f(q - e)) / (2 * h))
    return np.stack(cols, axis=-1)


def rot_about(axis, angle):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K


# ---- single link ------------------------------------------------------------------------------------
def test_link_tip_matches_paper_formula():
    rng = np.random.default_rng(0)
    rho = rng.uniform(0.02, 1.0, 50)
    alpha = rng.uniform(-np.pi, np.pi, 50)
    beta = rng.uniform(1e-3, np.pi, 50)
    Q = link_tip(rho, alpha, beta)
    ref = np.stack(
        [rho * (1 - np.cos(beta)) * np.cos(alpha), rho * (1 - np.cos(beta)) * np.sin(alpha), rho * np.sin(beta)],
        axis=-1,
    )
    np.testing.assert_allclose(Q, ref, atol=1e-15)


@pytest.mark.parametrize("beta_scale", [1.0, 1e-9 / np.pi])
def test_link_params_round_trip(beta_scale):
    rng = np.random.default_rng(1)
    Q, L, alpha, beta = random_links(rng, 200, 1, beta_scale=beta_scale)
    rho, a, b = link_params(Q)
    np.testing.assert_allclose(b, beta, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(rho * b, L, rtol=1e-12)
    np.testing.assert_allclose(link_tip(rho, a, b), Q, atol=1e-12 * 0.05)
    # alpha compared on the circle
    np.testing.assert_allclose(np.cos(a - alpha), 1.0, atol=1e-12)


def test_link_params_paper_inverse_relations():
    """Against the paper's arccos formula for beta <= pi."""
    rng = np.random.default_rng(2)
    Q, *_ = random_links(rng, 100, 1)
    Q = Q[:, 0]
    r = np.hypot(Q[:, 0], Q[:, 1])
    rho_p = np.sum(Q**2, -1) / (2 * r)
    beta_p = np.arccos(1 - r / rho_p)
    rho, alpha, beta = link_params(Q)
    np.testing.assert_allclose(rho, rho_p, rtol=1e-12)
    np.testing.assert_allclose(beta, beta_p, rtol=1e-9)
    np.testing.assert_allclose(np.tan(alpha), Q[:, 1] / Q[:, 0], rtol=1e-9, atol=1e-12)


def test_straight_link_exact(recwarn):
    rho, alpha, beta = link_params(np.array([[0.0, 0.0, 0.05], [0.0, 0.0, 0.09]]))
    assert np.all(np.isinf(rho)) and np.all(alpha == 0.0) and np.all(beta == 0.0)
    np.testing.assert_array_equal(link_rotation([0.0, 0.0, 0.07]), np.eye(3))
    np.testing.assert_allclose(link_point([0.0, 0.0, 0.08], [0.0, 0.25, 1.0]), [[0, 0, 0], [0, 0, 0.02], [0, 0, 0.08]])
    assert len(recwarn) == 0


def test_link_rotation_is_rotation_about_bend_axis():
    rng = np.random.default_rng(3)
    Q, _, alpha, beta = random_links(rng, 100, 1)
    R = link_rotation(Q[:, 0])
    np.testing.assert_allclose(R @ np.swapaxes(R, -1, -2), np.broadcast_to(np.eye(3), R.shape), atol=1e-13)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-13)
    for n in range(10):
        ref = rot_about([-np.sin(alpha[n, 0]), np.cos(alpha[n, 0]), 0.0], beta[n, 0])
        np.testing.assert_allclose(R[n], ref, atol=1e-12)
    # the tip axis is the arc tangent
    t = link_point(Q[:, 0], 1.0) - link_point(Q[:, 0], 1.0 - 1e-6)
    t /= np.linalg.norm(t, axis=-1, keepdims=True)
    np.testing.assert_allclose(R[:, :, 2], t, atol=1e-5)


def test_link_point_on_arc():
    """F(gamma) against the paper's Eq. 4 with the arc parameters; every point is at rho from the centre."""
    rng = np.random.default_rng(4)
    Q, L, alpha, beta = random_links(rng, 50, 1)
    rho = L / beta
    gamma = rng.random((50, 1))
    F = link_point(Q, gamma)[:, 0]
    b, a, r, g = beta[:, 0], alpha[:, 0], rho[:, 0], gamma[:, 0]
    ref = np.stack([r * (1 - np.cos(b * g)) * np.cos(a), r * (1 - np.cos(b * g)) * np.sin(a), r * np.sin(b * g)], -1)
    np.testing.assert_allclose(F, ref, atol=1e-14)
    np.testing.assert_allclose(link_point(Q, 1.0), Q, atol=1e-15)


def test_euler_convention():
    eta = np.array([0.3, -0.2, 0.5])
    ref = rot_about([0, 0, 1], 0.3) @ rot_about([0, 1, 0], -0.2) @ rot_about([1, 0, 0], 0.5)
    np.testing.assert_allclose(euler_to_matrix(eta), ref, atol=1e-14)


# ---- the arm --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("K", [1, 2, 3, 4])
def test_forward_equals_product_formula(K):
    rng = np.random.default_rng(10 + K)
    arm = ContinuumArm(n_links=K)
    Q, *_ = random_links(rng, 20, K)
    y, R = arm.forward(Q.reshape(20, -1))
    y_ref = np.zeros((20, 3))
    R_ref = np.broadcast_to(np.eye(3), (20, 3, 3)).copy()
    for i in range(K):
        y_ref += np.einsum("nij,nj->ni", R_ref, Q[:, i])
        R_ref = R_ref @ link_rotation(Q[:, i])
    np.testing.assert_allclose(y, y_ref, atol=1e-15)
    np.testing.assert_allclose(R, R_ref, atol=1e-13)
    np.testing.assert_allclose(arm.point(Q.reshape(20, -1), K), y, atol=1e-15)


def test_forward_with_base_is_eq5():
    rng = np.random.default_rng(5)
    arm = ContinuumArm(with_base=True)
    Q, *_ = random_links(rng, 10, 3)
    eta = rng.normal(0, 0.4, (10, 3))
    Q0 = rng.normal(0, 0.05, (10, 3))
    q = np.concatenate([eta, Q0, Q.reshape(10, -1)], -1)
    y, R = arm.forward(q)
    y_loc, R_loc = ContinuumArm().forward(Q.reshape(10, -1))
    R0 = euler_to_matrix(eta)
    np.testing.assert_allclose(y, Q0 + np.einsum("nij,nj->ni", R0, y_loc), atol=1e-15)
    np.testing.assert_allclose(R, R0 @ R_loc, atol=1e-13)
    np.testing.assert_allclose(arm.backbone(q, 7)[:, 0], Q0, atol=1e-15)


def test_point_and_backbone():
    rng = np.random.default_rng(6)
    arm = ContinuumArm()
    Q, *_ = random_links(rng, 8, 3)
    q = Q.reshape(8, -1)
    bb = arm.backbone(q, 10)
    assert bb.shape == (8, 31, 3)
    s = np.arange(31) / 10
    np.testing.assert_allclose(bb, arm.point(q[:, None, :], s[None, :]), atol=1e-15)
    np.testing.assert_allclose(arm.point(q, 1.0), Q[:, 0], atol=1e-15)
    np.testing.assert_allclose(arm.point(q, 0.0), 0.0, atol=1e-15)
    # arc length along the sampled backbone matches the link lengths
    fine = arm.backbone(q, 2000)
    seg = np.linalg.norm(np.diff(fine, axis=1), axis=-1)
    np.testing.assert_allclose(seg.reshape(8, 3, 2000).sum(-1), arm.lengths(q), rtol=1e-6)


def test_lengths_feasible_limits():
    arm = ContinuumArm()
    q = arm.rest_q()
    np.testing.assert_allclose(arm.lengths(q), 0.05)
    assert arm.feasible(q)
    assert not arm.feasible(q * 0.9)  # shorter than rest
    assert not arm.feasible(q * 1.81)
    bent = link_tip(0.05 / 3.3, 0.0, 3.3)  # beta > pi: the bend limit
    assert not arm.feasible(np.concatenate([bent, q[3:]]))
    ok = link_tip(0.07 / 3.0, 1.0, 3.0)
    assert arm.feasible(np.concatenate([ok, q[3:]]))
    assert arm.feasible(arm.clip_to_limits(np.concatenate([bent, q[3:] * 2.0])))


def random_configs(rng, arm, n, beta_scale=1.0):
    Q, *_ = random_links(rng, n, arm.n_links, arm=arm, beta_scale=beta_scale)
    q = Q.reshape(n, -1)
    if arm.with_base:
        q = np.concatenate([rng.normal(0, 0.3, (n, 3)), rng.normal(0, 0.05, (n, 3)), q], -1)
    return q


def rel_err(a, b):
    return np.abs(a - b).max() / max(np.abs(b).max(), 1e-12)


@pytest.mark.parametrize("with_base", [False, True])
@pytest.mark.parametrize("K", [1, 2, 3])
@pytest.mark.parametrize("beta_scale", [1.0, 1e-9, 0.0])
def test_jacobian_vs_finite_differences(K, with_base, beta_scale):
    rng = np.random.default_rng(100 * K + int(with_base))
    arm = ContinuumArm(n_links=K, with_base=with_base)
    if beta_scale == 0.0:
        q = np.tile(arm.rest_q(), (3, 1))
        q[:, arm.dof - 3 * K + 2 :: 3] *= 1.3
    else:
        q = random_configs(rng, arm, 3, beta_scale)
    for s in [None, 0.0, 0.37 * K, K / 2, 1.0, float(K), rng.uniform(0, K, 3)]:
        J = arm.jacobian(q, s)
        Jfd = fd_jacobian(lambda x, s=s: arm.point(x, K if s is None else s), q)
        assert rel_err(J, Jfd) < 1e-6, (s, rel_err(J, Jfd))
    direction = np.array([0.3, -0.2, 1.0])
    Jt = arm.task_jacobian(q, direction)
    Jt_fd = fd_jacobian(lambda x: arm.task(x, direction), q)
    assert rel_err(Jt, Jt_fd) < 1e-6


def test_task_orientation_definition():
    arm = ContinuumArm()
    rng = np.random.default_rng(8)
    q = random_configs(rng, arm, 5)
    y, R = arm.forward(q)
    W = arm.task(q, R[:, :, 2])  # desired = current tip axis -> theta = 0
    np.testing.assert_allclose(W[:, 3:], 0.0, atol=1e-12)
    np.testing.assert_allclose(W[:, :3], y)
    # quaternion turning e3 onto V (in the tip frame): [cos w/2, sin w/2 u], theta = its [z2, z3]
    V = np.array([0.0, 0.0, 1.0])
    Vt = np.einsum("nji,j->ni", R, V)
    omega = np.arccos(np.clip(Vt[:, 2], -1, 1))
    u = np.cross([0, 0, 1.0], Vt)
    u /= np.linalg.norm(u, axis=-1, keepdims=True)
    np.testing.assert_allclose(arm.task(q)[:, 3:], (np.sin(omega / 2)[:, None] * u)[:, :2], atol=1e-12)


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda a: a.forward(np.zeros(8)), "trailing dimension 9"),
        (lambda a: a.forward(np.full(9, np.nan)), "NaN"),
        (lambda a: a.forward(np.zeros(9)), "zero length"),
        (lambda a: a.point(a.rest_q(), 3.5), "s: must lie"),
        (lambda a: a.backbone(a.rest_q(), 0), "n_per_link"),
        (lambda a: a.jacobian(np.r_[0, 0, -0.05, 0, 0, 0.05, 0, 0, 0.05]), "negative link axis"),
    ],
)
def test_bad_input_raises(call, match):
    with pytest.raises(ValueError, match=match):
        call(ContinuumArm())


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"n_links": 0}, "n_links"),
        ({"rest_length_m": -0.1}, "rest_length_m"),
        ({"rest_length_m": float("nan")}, "rest_length_m"),
        ({"max_bend_rad": 4.0}, "max_bend_rad"),
        ({"max_elongation": -1.0}, "max_elongation"),
    ],
)
def test_bad_parameters(kwargs, match):
    with pytest.raises(ValueError, match=match):
        ContinuumArm(**kwargs)


def test_single_link_functions_bad_input():
    with pytest.raises(ValueError, match="Q: expected trailing"):
        link_params(np.zeros(2))
    with pytest.raises(ValueError, match="gamma"):
        link_point([0, 0, 0.05], 1.5)
    with pytest.raises(ValueError, match="rho"):
        link_tip(-1.0, 0.0, 0.1)
    with pytest.raises(ValueError, match="eta"):
        euler_to_matrix([0.0, np.inf, 0.0])


def test_link_shape_is_the_bend_vector_and_the_elongation():
    from stiffflop_mj.kinematics.link import link_shape

    rng = np.random.default_rng(11)
    rho, alpha, beta = rng.uniform(0.02, 0.3, 20), rng.uniform(-np.pi, np.pi, 20), rng.uniform(0.0, 3.0, 20)
    Q = link_tip(rho, alpha, beta)
    s = link_shape(Q, 0.05)
    np.testing.assert_allclose(s[:, 0], -beta * np.sin(alpha), atol=1e-12)
    np.testing.assert_allclose(s[:, 1], beta * np.cos(alpha), atol=1e-12)
    np.testing.assert_allclose(s[:, 2], rho * beta - 0.05, atol=1e-12)  # arc length minus L0
    np.testing.assert_allclose(link_shape([0.0, 0.0, 0.07], 0.05), [0.0, 0.0, 0.02], atol=1e-15)
    with pytest.raises(ValueError, match="zero length"):
        link_shape(np.zeros(3), 0.05)


def test_kinematics_command_prints_the_tour_and_writes_its_figure(tmp_path, capsys) -> None:
    from stiffflop_mj.cli.main import main

    assert main(["kinematics", "--out", str(tmp_path / "k")]) == 0
    printed = capsys.readouterr().out
    assert "K = 3 links of L0 = 50 mm" in printed and "max tip error" in printed
    assert (tmp_path / "k" / "kinematics.png").stat().st_size > 10_000
    a_file = tmp_path / "file"
    a_file.write_text("")
    assert main(["kinematics", "--out", str(a_file)]) == 2
    assert "--out" in capsys.readouterr().err
    assert main(["kinematics", "--n-links", "1", "--out", str(tmp_path / "one")]) == 2
    assert "--n-links" in capsys.readouterr().err


def test_an_empty_batch_gives_empty_results() -> None:
    arm = ContinuumArm()
    q = np.zeros((0, arm.dof))
    assert arm.forward(q)[0].shape == (0, 3)
    assert arm.point(q, 1.0).shape == (0, 3)
    assert arm.jacobian(q, 1.0).shape == (0, 3, arm.dof)  # s given: the same as without
    assert arm.jacobian(q).shape == (0, 3, arm.dof)


@pytest.mark.parametrize("K", [2, 3])
@pytest.mark.parametrize("with_base", [False, True])
def test_point_and_jacobian_are_point_and_jacobian(K: int, with_base: bool) -> None:
    """One chain of the frames for both: the same numbers as forward/point and jacobian on their own."""
    arm = ContinuumArm(n_links=K, with_base=with_base)
    rng = np.random.default_rng(K)
    q = arm.clip_to_limits(arm.rest_q() + rng.normal(0.0, 0.01, (7, arm.dof)))
    y, J = arm.point_and_jacobian(q)
    assert np.array_equal(y, arm.forward(q)[0]) and np.array_equal(J, arm.jacobian(q))
    for s in (0.4, K / 2, float(K)):
        p, Js = arm.point_and_jacobian(q, s)
        assert np.array_equal(p, arm.point(q, s)) and np.array_equal(Js, arm.jacobian(q, s))
