"""Shape controller: shape coordinates, inverse statics, closed loop, tracking and trajectory execution."""

from __future__ import annotations

import math

import numpy as np
import pytest

from stiffflop_mj.kinematics.arm import ContinuumArm
from stiffflop_mj.kinematics.link import link_params
from stiffflop_mj.physics.arm_model import ArmParams
from stiffflop_mj.physics.consistency import random_configurations
from stiffflop_mj.physics.control import (
    ShapeController,
    actuation_limits,
    clip_motion_to_actuation,
    clip_to_actuation,
    execute,
    fast_execute_params,
    motion_joint_loads,
    motion_loads,
    pressures_from_q,
    q_from_pressures,
    q_from_shape,
    rows_matmul,
    shape_from_q,
)
from stiffflop_mj.physics.sim import Simulation

L0 = 0.05


def test_shape_coordinates_match_the_paper_parameters() -> None:
    rng = np.random.default_rng(0)
    arm = ContinuumArm(n_links=4)
    q = random_configurations(ArmParams(n_segments=4), 1, rng)[0]
    s = shape_from_q(q, L0)
    rho, alpha, beta = link_params(q.reshape(4, 3))
    np.testing.assert_allclose(np.hypot(s[:, 0], s[:, 1]), beta, rtol=1e-12)
    np.testing.assert_allclose(s[:, 0], -beta * np.sin(alpha), atol=1e-12)
    np.testing.assert_allclose(s[:, 1], beta * np.cos(alpha), atol=1e-12)
    np.testing.assert_allclose(s[:, 2] + L0, arm.lengths(q), rtol=1e-12)
    np.testing.assert_allclose(q_from_shape(s, L0), q, atol=1e-14)
    # smooth through the straight link
    np.testing.assert_allclose(shape_from_q([0.0, 0.0, 0.07], L0), [[0.0, 0.0, 0.02]], atol=1e-15)
    np.testing.assert_allclose(q_from_shape(np.zeros((1, 3)), L0), [0.0, 0.0, L0], atol=1e-15)
    with pytest.raises(ValueError, match="q"):
        shape_from_q(np.zeros(4), L0)


def test_feedforward_inverts_the_linear_statics() -> None:
    p = ArmParams(gravity=False)
    ctrl = ShapeController(p)
    rng = np.random.default_rng(1)
    pressures = rng.uniform(0.0, 1.0, (3, 3)) * p.p_max_pa
    S = np.array([p.bend_stiffness_nm_per_rad] * 2 + [p.axial_stiffness_n_per_m])
    q = q_from_shape(pressures @ p.chamber_matrix().T / S, L0)
    np.testing.assert_allclose(ctrl.feedforward(q), pressures, rtol=1e-9, atol=1e-6)
    assert ctrl.reachable(q)
    # a bend without elongation needs negative pressure: clipped, and flagged unreachable
    bent = ContinuumArm(n_links=3).clip_to_limits(np.array([0.02, 0.0, 0.045] * 3))
    assert not ctrl.reachable(bent)
    assert np.all(ctrl.feedforward(bent) >= 0.0)


def test_pressure_coordinates_are_the_controllers_feedforward() -> None:
    """pressures_from_q is the gravity-free inverse statics per unit p_max (the controller's feedforward,
    unclipped), and q_from_pressures inverts it anywhere, also outside [0, 1]."""
    p = ArmParams(gravity=False)
    ctrl = ShapeController(p)
    rng = np.random.default_rng(4)
    u = rng.uniform(0.0, 1.0, (6, 9))
    q = q_from_pressures(p, u)
    for row_q, row_u in zip(q, u, strict=True):
        np.testing.assert_allclose(ctrl.feedforward(row_q).reshape(-1) / p.p_max_pa, row_u, atol=1e-9)
    wide = rng.uniform(-0.3, 1.3, (4, 2, 9))  # bends beyond pi, shortening: still one-to-one
    np.testing.assert_allclose(pressures_from_q(p, q_from_pressures(p, wide)), wide, atol=1e-9)
    # far beyond, within_limits clips the shape as the arm's limits do, instead of wrapping the arc around
    arm = ContinuumArm(n_links=3)
    wild = rng.uniform(-3.0, 4.0, (20, 9))
    held = q_from_pressures(p, wild, within_limits=True)
    np.testing.assert_allclose(arm.clip_to_limits(held), held, atol=1e-12)
    assert np.all(arm.bends(held) <= p.max_bend_rad + 1e-12)
    np.testing.assert_allclose(pressures_from_q(p, ContinuumArm(n_links=3).rest_q()), 0.0, atol=1e-12)
    even = q_from_pressures(p, np.full(9, 0.5))  # equal pressures: straight, longer
    np.testing.assert_allclose(even.reshape(3, 3)[:, :2], 0.0, atol=1e-12)
    assert np.all(even.reshape(3, 3)[:, 2] > L0)
    with pytest.raises(ValueError, match="u: contains NaN"):
        q_from_pressures(p, np.full(9, np.nan))
    with pytest.raises(ValueError, match=r"u: expected a trailing dimension 9 \(3 per segment, K = 3\)"):
        q_from_pressures(p, np.zeros(4))
    for f in (q_from_pressures, pressures_from_q, clip_to_actuation):  # six entries: a two-segment arm's
        with pytest.raises(ValueError, match="trailing dimension 9"):
            f(p, even[:6])
    with pytest.raises(ValueError, match=r"load_offset: expected finite loads of shape \(\.\.\., 3, 3\)"):
        clip_to_actuation(p, even, load_offset=np.zeros((2, 3)))


def test_clip_to_actuation_keeps_reachable_and_projects_the_rest() -> None:
    p = ArmParams(gravity=False)
    ctrl = ShapeController(p)
    rng = np.random.default_rng(2)
    reachable = random_configurations(p, 5, rng)
    np.testing.assert_array_equal(clip_to_actuation(p, reachable), reachable)  # as given, bit for bit
    arm = ContinuumArm(n_links=3)
    wild = arm.clip_to_limits(arm.rest_q() + rng.normal(0.0, 0.03, (20, 9)))
    clipped = clip_to_actuation(p, wild)
    assert clipped.shape == wild.shape
    mixed = reachable.copy()
    mixed[:, 3:6] = wild[:5, 3:6]  # segment 2 out of range (where wild's is), segments 1 and 3 in range
    out = clip_to_actuation(p, mixed)
    np.testing.assert_array_equal(out[:, [0, 1, 2, 6, 7, 8]], reachable[:, [0, 1, 2, 6, 7, 8]])
    moved = np.any(clip_to_actuation(p, wild[:5])[:, 3:6] != wild[:5, 3:6], axis=1)
    assert moved.any()
    np.testing.assert_array_equal(out[moved, 3:6], clip_to_actuation(p, wild[:5])[moved, 3:6])
    assert all(ctrl.reachable(row, margin=-1e-9) for row in clipped)
    assert not all(ctrl.reachable(row) for row in wild)
    # with gravity, the model-based projection holds the arm inside the pressure range too
    sim = Simulation(params=ArmParams(gravity=True))
    heavy = ShapeController(sim)
    projected = heavy.clip_to_reachable(wild[:5])
    assert projected.shape == (5, 9)
    assert all(heavy.reachable(row, margin=-0.01) for row in projected)
    inside = random_configurations(ArmParams(gravity=True), 2, rng, controller=heavy)
    np.testing.assert_array_equal(heavy.clip_to_reachable(inside), inside)
    # a bend away from chamber 1 without elongation: chamber 1 alone, so dL = (80 % / 3) (beta / pi) L0
    one = ContinuumArm(n_links=1)
    q1 = clip_to_actuation(ArmParams(n_segments=1), q_from_shape(np.array([[0.0, -math.pi / 2, 0.0]]), L0))
    beta = one.bends(q1)[0]
    assert beta > 0.3
    assert one.lengths(q1)[0] == pytest.approx(L0 * (1 + 0.8 / 3 * beta / math.pi))


def test_actuation_limits_agree_with_the_controllers_reachability() -> None:
    """The IK's view of the chambers (ik.ShapeLimits) says 'inside' exactly when the controller's
    feedforward pressures, gravity included, are within [margin, 1 - margin] p_max."""
    sim = Simulation(params=ArmParams(gravity=True))
    ctrl = ShapeController(sim)
    arm = ContinuumArm(n_links=3)
    rng = np.random.default_rng(5)
    q = arm.clip_to_limits(arm.rest_q() + rng.normal(0.0, 0.01, (40, 9)))
    q[:, 2::3] += 0.02  # elongated, so that many are inside
    q = arm.clip_to_limits(q)
    static = np.stack([ctrl.load(s) - ctrl._S * s for s in shape_from_q(q, L0)])
    for margin in (0.0, 0.1):
        lim = actuation_limits(sim.params, margin=margin, load_offset=static)
        inside = lim.contains(arm, q, tol=0.0)
        expected = np.array([ctrl.reachable(row, margin=margin) for row in q])
        np.testing.assert_array_equal(inside, expected)
        assert 0 < expected.sum() < len(q)  # both cases occur
    # the motion's loads: at rest along a still trajectory they are the static loads
    still = np.repeat(q[:1], 5, axis=0)
    np.testing.assert_allclose(motion_loads(ctrl, still, 1.0), np.repeat(static[:1], 5, axis=0), atol=1e-9)
    with pytest.raises(ValueError, match="margin"):
        actuation_limits(sim.params, margin=0.6)
    with pytest.raises(ValueError, match="load_offset"):
        actuation_limits(sim.params, load_offset=np.zeros((2, 2)))


@pytest.mark.parametrize("n_segments", [1, 2, 3])
@pytest.mark.parametrize("n_bodies", [5, 10])
@pytest.mark.parametrize("gravity", [False, True])
def test_closed_loop_reaches_the_analytic_shape(n_segments: int, n_bodies: int, gravity: bool) -> None:
    p = ArmParams(n_segments=n_segments, n_bodies=n_bodies, gravity=gravity)
    sim = Simulation(params=p)
    ctrl = ShapeController(sim)
    rng = np.random.default_rng(100 * n_segments + n_bodies)
    q = random_configurations(p, 1, rng, controller=ctrl)[0]
    arm = p.arm
    # open loop: feedforward only
    sim.set_pressures(ctrl.feedforward(q))
    sim.settle()
    open_err = np.linalg.norm(sim.tip() - arm.forward(q)[0]) / p.arm_length_m
    if not gravity:
        assert open_err < 0.04
    res = ctrl.drive(sim, q)
    assert res.converged
    tip_err = np.linalg.norm(sim.tip() - arm.forward(q)[0]) / p.arm_length_m
    assert tip_err < (0.005 if gravity else 0.002)
    assert tip_err < open_err
    backbone = np.max(np.linalg.norm(sim.backbone(10) - arm.backbone(q, 10), axis=-1)) / p.arm_length_m
    # the chain of N disks is a polygon around the arc: coarser for N = 5 (target <= 2 % is for N = 10)
    assert backbone < (0.02 if n_bodies == 10 else 0.04) + (0.01 if gravity else 0.0)
    np.testing.assert_allclose(sim.measured_q(), q, atol=0.005 * p.arm_length_m)


def test_reachable_extremes_bend_and_elongation() -> None:
    """Drive one segment to 172 deg of bend and to +78 % elongation under closed-loop control."""
    p = ArmParams(n_segments=1, gravity=False)
    sim = Simulation(params=p)
    ctrl = ShapeController(sim)
    beta = math.radians(172.0)
    # the bend needs one chamber only, which also elongates by beta / pi * 80 % / 3
    length = L0 * (1 + p.max_elongation / 3 * beta / math.pi + 0.05)  # + 5 %: the other chambers > 0
    bent = q_from_shape(np.array([[0.0, -beta, length - L0]]), L0)  # away from chamber 1 (alpha = pi)
    res = ctrl.drive(sim, bent)
    assert res.converged
    assert ContinuumArm(n_links=1).bends(sim.measured_q())[0] >= math.radians(170.0)
    long = np.array([0.0, 0.0, 1.78 * L0])
    res = ctrl.drive(sim, long)
    assert res.converged
    assert ContinuumArm(n_links=1).lengths(sim.measured_q())[0] >= 1.75 * L0


def _smooth_trajectory(p: ArmParams, T: int, duration_s: float, rng: np.random.Generator) -> np.ndarray:
    """A smooth random q(t) (T, 3K) starting at rest: pressures moving inside [0.25, 0.75] p_max, mapped
    by the statics."""
    t = np.linspace(0.0, duration_s, T)[:, None, None]
    K = p.n_segments
    mean = rng.uniform(0.35, 0.65, (K, 3))
    amp = rng.uniform(-0.1, 0.1, (K, 3))
    freq = rng.uniform(0.2, 0.5, (K, 3))
    pressures = (mean + 2 * amp * np.sin(np.pi * freq * t) ** 2 - amp) * p.p_max_pa
    S = np.array([p.bend_stiffness_nm_per_rad] * 2 + [p.axial_stiffness_n_per_m])
    return q_from_shape(pressures @ p.chamber_matrix().T / S, p.rest_length_m)


@pytest.mark.parametrize("gravity", [False, True])
def test_execute_tracks_a_trajectory(gravity: bool) -> None:
    p = fast_execute_params(gravity=gravity)
    assert (p.n_bodies, p.timestep_s, p.n_segments) == (5, 0.005, 3)
    sim = Simulation(params=p)
    q = _smooth_trajectory(p, 40, 2.0, np.random.default_rng(5))
    points = execute(sim, q, 2.0, n_per_link=6)
    assert points.shape == (40, 3 * 6 + 1, 3)
    ref = p.arm.backbone(q, 6)
    tip_err = np.linalg.norm(points[:, -1] - ref[:, -1], axis=-1) / p.arm_length_m
    assert tip_err.mean() < (0.015 if gravity else 0.01)
    assert tip_err.max() < 0.04
    again = execute(sim, q, 2.0, n_per_link=6)
    np.testing.assert_array_equal(points, again)  # execute resets: same input, same output


def test_motion_loads_are_recomputed_for_another_trajectory_or_duration() -> None:
    """The controller caches the last motion's loads (the backend asks twice); the cache is keyed on q(t)
    and the duration, and a fresh controller computes the same loads."""
    p = fast_execute_params()
    sim = Simulation(params=p)
    ctrl = ShapeController(sim)
    rng = np.random.default_rng(2)
    q1, q2 = _smooth_trajectory(p, 30, 2.0, rng), _smooth_trajectory(p, 30, 2.0, rng)
    a = motion_loads(ctrl, q1, 2.0)
    b = motion_loads(ctrl, q2, 2.0)
    slow = motion_loads(ctrl, q2, 1.0)
    assert np.abs(a - b).max() > 1e-3 * np.abs(a).max()
    assert np.abs(slow - b).max() > 1e-6 * np.abs(b).max()  # the inertial and damping loads change
    np.testing.assert_array_equal(motion_loads(ctrl, q1, 2.0), a)
    np.testing.assert_array_equal(motion_loads(ShapeController(sim), q1, 2.0), a)
    # a q(t) changed at a few samples (as by clipping) reuses the other rows: the same numbers as afresh
    q3 = q1.copy()
    q3[[4, 17]] *= 1.01
    part = motion_loads(ctrl, q3, 2.0)
    np.testing.assert_array_equal(part, motion_loads(ShapeController(sim), q3, 2.0))
    changed = np.flatnonzero(np.any(part != a, axis=(1, 2)))
    assert 4 in changed and 17 in changed and changed.size <= 10
    joints = motion_joint_loads(ctrl, q3, 2.0)
    assert joints.shape == (30, 3 * 5 * 2 + 3 * 4)
    np.testing.assert_array_equal(joints, motion_joint_loads(ShapeController(sim), q3, 2.0))


def test_the_motion_projection_and_static_loads_are_their_reference_computations() -> None:
    """clip_motion_to_actuation is clip_to_actuation under the motion's own loads, bit for bit, also where
    it clips; static_loads is (load, joint_loads) from one RNE call; rows_matmul is the stacked product."""
    p = fast_execute_params()
    sim = Simulation(params=p)
    ctrl = ShapeController(sim)
    q = _smooth_trajectory(p, 30, 2.0, np.random.default_rng(5))
    q[10:14] *= 1.6  # beyond what the chambers hold at these samples
    reference = clip_to_actuation(p, q, load_offset=motion_loads(ShapeController(sim), q, 2.0))
    assert np.any(reference != q)
    np.testing.assert_array_equal(clip_motion_to_actuation(ctrl, q, 2.0), reference)
    shape = shape_from_q(q[3], p.rest_length_m)
    load, joints = ctrl.static_loads(shape)
    fresh = ShapeController(sim)
    np.testing.assert_array_equal(load, fresh.load(shape))
    np.testing.assert_array_equal(joints, fresh.joint_loads(shape))
    with pytest.raises(ValueError, match="built with a model"):
        ShapeController(p).static_loads(shape)
    a, m = np.random.default_rng(6).normal(size=(7, 4, 3)), np.random.default_rng(7).normal(size=(3, 2))
    np.testing.assert_allclose(rows_matmul(a, m), a @ m, rtol=1e-14, atol=1e-15)
    assert rows_matmul(a, m).shape == (7, 4, 2)


def test_track_follows_a_moving_target() -> None:
    p = ArmParams(n_segments=2, n_bodies=5, gravity=False)
    sim = Simulation(params=p)
    ctrl = ShapeController(sim)
    dt = 0.01
    q = _smooth_trajectory(p, 202, 2.01, np.random.default_rng(9))
    rate = np.gradient(q, dt, axis=0)
    accel = np.gradient(rate, dt, axis=0)
    assert ctrl.drive(sim, q[0]).converged
    errs = []
    for k in range(200):
        ctrl.track(sim, 0.5 * (q[k] + q[k + 1]), dt, q_rate=rate[k], q_accel=accel[k])
        sim.step(round(dt / sim.timestep))
        errs.append(np.linalg.norm(sim.tip() - p.arm.forward(q[k + 1])[0]))
    moving = np.linalg.norm(p.arm.forward(q[-1])[0] - p.arm.forward(q[0])[0])
    assert moving > 0.01
    assert np.mean(errs) < 0.01 * p.arm_length_m


def test_bad_inputs_raise() -> None:
    p = ArmParams(n_segments=2, n_bodies=5)
    ctrl = ShapeController(p)
    with pytest.raises(ValueError, match="q_target"):
        ctrl.feedforward(np.zeros(5))
    with pytest.raises(ValueError, match="q_target"):
        ctrl.feedforward(np.full(6, np.nan))
    with pytest.raises(ValueError, match="params"):
        ShapeController("arm")  # type: ignore[arg-type]
    from_arm = ShapeController(ContinuumArm(n_links=2))
    np.testing.assert_allclose(from_arm.feedforward(np.tile([0.0, 0.0, L0], 2)), 0.0, atol=1e-9)
    with pytest.raises(ValueError, match="integral_gain"):
        ShapeController(p, integral_gain_per_s=-1.0)
    sim = Simulation(params=p)
    q = np.tile([0.0, 0.0, L0], 2)
    for kw, name in (({"max_time_s": float("inf")}, "max_time_s"), ({"tol_m": -1.0}, "tol_m"),
                     ({"control_dt_s": float("nan")}, "control_dt_s")):
        with pytest.raises(ValueError, match=f"{name}: must be a finite number > 0"):
            ctrl.drive(sim, q, **kw)
    with pytest.raises(ValueError, match=r"shape: expected shape \(2, 3\) \(one row per segment\)"):
        ctrl.load(np.zeros((3, 3)))
    with pytest.raises(ValueError, match="shape_rate: expected shape"):
        ctrl.load(np.zeros((2, 3)), np.zeros(6))
    with pytest.raises(ValueError, match="NaN or inf"):  # never a NaN pressure into MuJoCo
        ctrl.update(sim, np.full((2, 3), np.nan), 0.01)
    with pytest.raises(ValueError, match="NaN or inf"):
        ctrl.track(sim, q, float("nan"))
    with pytest.raises(ValueError, match="q_traj"):
        execute(sim, np.zeros((10, 9)), 1.0)
    with pytest.raises(ValueError, match="duration_s"):
        execute(sim, np.tile([0.0, 0.0, L0], (10, 2)), 0.0)
    with pytest.raises(ValueError, match="sim_or_params"):
        execute("sim", np.tile([0.0, 0.0, L0], (10, 2)), 1.0)  # type: ignore[arg-type]
