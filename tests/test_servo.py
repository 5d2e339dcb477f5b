"""Chamber servos inside the model: statics against the analytic model, bounded pressures, rollouts in C
that match stepping from Python and do not depend on the batch or the thread count."""

from __future__ import annotations

import numpy as np
import pytest

from stiffflop_mj.kinematics.arm import ContinuumArm
from stiffflop_mj.physics.arm_model import ArmParams, build_arm_spec
from stiffflop_mj.physics.control import ShapeController, fast_execute_params, q_from_shape
from stiffflop_mj.physics.servo import ChainSag, ServoRollouts, execute_in_simulation, servo_plan
from stiffflop_mj.physics.shape_fit import fit_shape, fit_shapes
from stiffflop_mj.physics.sim import Simulation
from stiffflop_mj.transfer.backends import PhysicsBackend


def _smooth(p: ArmParams, T: int, duration_s: float, rng: np.random.Generator, lo: float = 0.35,
            hi: float = 0.65) -> np.ndarray:
    """q(t) whose spring pressures move smoothly inside [lo, hi] p_max (reachable with headroom)."""
    t = np.linspace(0.0, duration_s, T)[:, None, None]
    K = p.n_segments
    mean, amp = rng.uniform(lo, hi, (K, 3)), rng.uniform(-0.1, 0.1, (K, 3))
    freq = rng.uniform(0.2, 0.5, (K, 3))
    pressures = (mean + 2 * amp * np.sin(np.pi * freq * t) ** 2 - amp) * p.p_max_pa
    S = np.array([p.bend_stiffness_nm_per_rad] * 2 + [p.axial_stiffness_n_per_m])
    return q_from_shape(pressures @ p.chamber_matrix().T / S, p.rest_length_m)


def test_servo_model_has_bounded_chamber_servos_and_body_sensors() -> None:
    p = fast_execute_params(servo_stiffness_ratio=2.0)
    m = build_arm_spec(p).compile()
    sim = Simulation(m, params=p)
    assert sim.servo
    act = [m.actuator(f"seg{i}/chamber{j}").id for i in (1, 2, 3) for j in (1, 2, 3)]
    np.testing.assert_allclose(m.actuator_forcerange[act], [[0.0, p.chamber_area_m2 * p.p_max_pa]] * 9)
    kp = p.servo_gain_pa_per_m
    # three servos add servo_stiffness_ratio x K_a to the segment's axial stiffness: 3 A^2 kp = 2 K_a
    assert 3 * p.chamber_area_m2 * kp == pytest.approx(2.0 * p.axial_stiffness_n_per_m)
    np.testing.assert_allclose(m.actuator_biasprm[act, 1], -p.chamber_area_m2 * kp)
    assert m.nsensordata == 3 * (p.n_bodies + 1) * 3
    # the sensors read the disks and segment ends in the base frame
    rng = np.random.default_rng(0)
    sim.set_chain_shape(rng.uniform(-0.05, 0.05, (3, 5, 2)), rng.uniform(0.0, 0.002, (3, 4)))
    pts = sim.data.sensordata.reshape(3, p.n_bodies + 1, 3)
    np.testing.assert_allclose(pts[:, -1], sim.segment_ends()[1:], atol=1e-12)
    np.testing.assert_allclose(pts[:, :-1], sim.chain_polylines()[:, 1:-1], atol=1e-12)
    with pytest.raises(ValueError, match="length servos"):
        sim.set_pressures(np.zeros((3, 3)))
    with pytest.raises(ValueError, match="servo_stiffness_ratio does not match"):
        Simulation(m, params=fast_execute_params())
    with pytest.raises(ValueError, match="servo_stiffness_ratio must be"):
        ArmParams(servo_stiffness_ratio=-1.0)


@pytest.mark.parametrize("gravity", [False, True])
def test_held_shape_reaches_the_analytic_segment_ends(gravity: bool) -> None:
    """A shape held by the servos: segment ends on the analytic model's; without the sag correction the
    joint sums are right but the ends under gravity are not."""
    p = fast_execute_params(servo_stiffness_ratio=2.0, gravity=gravity)
    sim = Simulation(params=p)
    ctrl = ShapeController(sim)
    s = np.array([[0.3, -0.2, 0.01], [0.1, 0.4, 0.015], [-0.3, 0.1, 0.012]])
    q = np.tile(q_from_shape(s, p.rest_length_m), (2, 1))
    target = p.arm.link_frames(q[0])[0]
    errors = {}
    for name, sag in (("corrected", ChainSag(sim.model, p)), ("uniform", None)):
        execute_in_simulation(sim, ctrl, sag, q, 1.0, settle_s=2.0)
        errors[name] = np.max(np.linalg.norm(sim.segment_ends() - target, axis=-1)) / p.arm_length_m
    assert errors["corrected"] < 5e-4
    if gravity:
        assert errors["uniform"] > 5 * errors["corrected"]


def test_a_trial_computes_the_chain_loads_of_each_sample_once(monkeypatch: pytest.MonkeyPatch) -> None:
    """``PhysicsBackend.execute`` asks the motion's loads twice (projection, set-points); when the chambers
    hold the request, the projection returns it as given and the chain's RNE runs once per sample."""
    from stiffflop_mj.physics.chain_loads import ChainLoads

    p = fast_execute_params(servo_stiffness_ratio=2.0)
    backend = PhysicsBackend(ContinuumArm(), duration_s=2.0, n_bodies=p.n_bodies, timestep_s=p.timestep_s)
    q = _smooth(p, 30, 2.0, np.random.default_rng(11))
    rows = []
    batch = ChainLoads.batch
    monkeypatch.setattr(ChainLoads, "batch", lambda self, s, v, a: rows.append(len(s)) or batch(self, s, v, a))
    backend.execute(q)
    assert sum(rows) == len(q)
    np.testing.assert_array_equal(backend.project(q), backend.arm.clip_to_limits(q))


def test_trials_run_on_the_unjammed_model() -> None:
    """The rollouts share their model with ``runner.sim``; a segment jammed there is unjammed first."""
    p = fast_execute_params(servo_stiffness_ratio=2.0)
    runner = ServoRollouts(p)
    q = _smooth(p, 20, 1.0, np.random.default_rng(2))
    free = runner.run([q], 1.0, n_per_link=4)[0]
    runner.sim.jam(1)
    np.testing.assert_array_equal(runner.run([q], 1.0, n_per_link=4)[0], free)
    assert not runner.sim.jammed().any()


def test_pressures_stay_in_the_chambers_range_for_unreachable_targets() -> None:
    p = fast_execute_params(servo_stiffness_ratio=2.0)
    forces = []
    sim = Simulation(params=p, hooks=[lambda m, d: forces.append(d.actuator_force[:9].copy())])
    ctrl = ShapeController(sim)
    arm = ContinuumArm()
    bent = q_from_shape(np.array([[2.5, 0.0, 0.0]] * 3), p.rest_length_m)  # the other chambers below 0
    long = q_from_shape(np.array([[0.0, 0.0, 0.06]] * 3), p.rest_length_m)  # beyond p_max: 0.04 m at most
    q = np.concatenate([np.linspace(arm.rest_q(), bent, 10), np.linspace(bent, long, 10)])
    execute_in_simulation(sim, ctrl, ChainSag(sim.model, p), q, 2.0, settle_s=0.1)
    pressure = np.array(forces) / p.chamber_area_m2
    assert pressure.min() >= 0.0 and pressure.max() <= p.p_max_pa * (1 + 1e-12)
    assert np.mean(pressure.max(axis=1) >= p.p_max_pa * (1 - 1e-9)) > 0.1  # saturated at both ends
    assert np.mean(pressure.min(axis=1) <= 1e-9 * p.p_max_pa) > 0.3


@pytest.mark.parametrize("gravity", [False, True])
def test_rollouts_track_a_trajectory_and_match_python_stepping(gravity: bool) -> None:
    p = fast_execute_params(servo_stiffness_ratio=2.0, gravity=gravity)
    runner = ServoRollouts(p)
    q = _smooth(p, 40, 2.0, np.random.default_rng(5))
    points = runner.run([q], 2.0, n_per_link=6)[0]
    assert points.shape == (40, 3 * 6 + 1, 3)
    tip_err = np.linalg.norm(points[:, -1] - p.arm.backbone(q, 6)[:, -1], axis=-1) / p.arm_length_m
    assert tip_err.mean() < 0.003 and tip_err.max() < 0.01
    sim = Simulation(params=p)
    stepped = execute_in_simulation(sim, ShapeController(sim), ChainSag(sim.model, p), q, 2.0, n_per_link=6)
    np.testing.assert_allclose(stepped, points, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(runner.run([q], 2.0, n_per_link=6)[0], points)  # same input, same output


def test_batches_do_not_depend_on_the_thread_count_or_the_batch() -> None:
    p = fast_execute_params(servo_stiffness_ratio=2.0)
    rng = np.random.default_rng(7)
    qs = [_smooth(p, 30, 1.5, rng) for _ in range(3)]
    one = ServoRollouts(p, nthread=1)
    two = ServoRollouts(p, nthread=2)
    try:
        a = one.run(qs, 1.5)
        b = two.run(qs, 1.5)
        singles = [one.run([q], 1.5)[0] for q in qs[::-1]][::-1]
    finally:
        two.close()
    for x, y, z in zip(a, b, singles, strict=True):
        np.testing.assert_array_equal(x, y)
        np.testing.assert_array_equal(x, z)
    backend = PhysicsBackend(ContinuumArm(), duration_s=1.5, nthread=2)
    many = backend.execute_many(qs)
    for q, body in zip(qs, many, strict=True):
        np.testing.assert_array_equal(body, backend.execute(q))


def test_plan_and_fit_helpers() -> None:
    p = fast_execute_params(servo_stiffness_ratio=2.0)
    sim = Simulation(params=p)
    ctrl = ShapeController(sim)
    q = _smooth(p, 11, 1.0, np.random.default_rng(3))
    plan = servo_plan(ctrl, None, q, 1.0, p.timestep_s)
    assert plan.controls.shape == (200, 9) and plan.samples.tolist() == list(range(0, 201, 20))
    # at rest on the target, set-point minus the servo term is the feedforward pressure
    C = p.chamber_matrix()
    ff = ctrl.load(plan.start) @ np.linalg.inv(C).T
    np.testing.assert_allclose(plan.hold - p.servo_gain_pa_per_m * (plan.start @ C).ravel() / p.chamber_area_m2,
                               ff.ravel(), rtol=1e-9, atol=1e-6)
    ends = np.stack([p.arm.link_frames(qi)[0] for qi in q])
    np.testing.assert_allclose(fit_shapes(ends, p.rest_length_m),
                               np.stack([fit_shape(e, p.rest_length_m) for e in ends]), atol=1e-13)
    with pytest.raises(ValueError, match="servo_stiffness_ratio must be > 0"):
        servo_plan(ShapeController(fast_execute_params()), None, q, 1.0, 0.005)
    with pytest.raises(ValueError, match="q_traj: expected shape"):
        servo_plan(ctrl, None, q[:, :4], 1.0, 0.005)
    with pytest.raises(ValueError, match="nthread"):
        ServoRollouts(p, nthread=0)
    with pytest.raises(ValueError, match="servo_stiffness_ratio > 0"):
        ServoRollouts(fast_execute_params())


def test_the_arm_alone_skips_collision_detection_with_the_same_bodies() -> None:
    """Nothing in the arm alone can touch (conaffinity 0 everywhere): collisions are off, bit for bit the
    same trials; a model with something to touch keeps them."""
    import mujoco

    from stiffflop_mj.physics.scene import load_scene_model
    from stiffflop_mj.physics.sim import skip_collisions_if_contact_free

    p = fast_execute_params(servo_stiffness_ratio=2.0)
    runner = ServoRollouts(p)
    contact = mujoco.mjtDisableBit.mjDSBL_CONTACT
    assert runner.model.opt.disableflags & contact
    rng = np.random.default_rng(3)
    trials = [_smooth(p, 101, 2.0, rng) for _ in range(2)]
    fast = runner.run(trials, 2.0)
    runner.model.opt.disableflags &= ~int(contact)
    full = runner.run(trials, 2.0)
    assert all(np.array_equal(a, b) for a, b in zip(fast, full, strict=True))
    scene = load_scene_model()
    assert not skip_collisions_if_contact_free(scene) and not scene.opt.disableflags & contact
