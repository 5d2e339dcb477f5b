"""Simulation wrapper: readouts against the analytic model, determinism, divergence, jamming, insertion,
contacts, validation."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

from stiffflop_mj.kinematics.arm import ContinuumArm
from stiffflop_mj.physics.arm_model import ArmParams, build_arm_spec
from stiffflop_mj.physics.sim import Simulation, SimulationDiverged, fit_q


def _random_pressures(sim: Simulation, rng: np.random.Generator, lo: float = 0.1, hi: float = 0.9
                      ) -> np.ndarray:
    return rng.uniform(lo, hi, (sim.n_segments, 3)) * sim.params.p_max_pa


@pytest.mark.parametrize("n_segments", [1, 2, 3])
@pytest.mark.parametrize("n_bodies", [5, 10])
def test_readouts_are_consistent_and_fit_the_chain(n_segments: int, n_bodies: int) -> None:
    sim = Simulation(params=ArmParams(n_segments=n_segments, n_bodies=n_bodies, gravity=False))
    arm = ContinuumArm(n_links=n_segments)
    sim.set_pressures(_random_pressures(sim, np.random.default_rng(n_segments * 10 + n_bodies)))
    assert sim.settle()
    q = sim.measured_q()
    assert q.shape == (3 * n_segments,)
    ends = sim.segment_ends()
    # the analytic kinematics of the fitted q passes exactly through the simulated segment ends
    np.testing.assert_allclose(arm.link_frames(q)[0], ends, atol=1e-12)
    bb = sim.backbone(8)
    assert bb.shape == (8 * n_segments + 1, 3)
    np.testing.assert_allclose(bb[0], 0.0, atol=1e-12)
    np.testing.assert_allclose(bb[8::8], ends[1:], atol=1e-12)
    np.testing.assert_allclose(sim.tip(), ends[-1], atol=1e-12)
    # without gravity every segment is close to an arc: the interior follows the analytic backbone
    dev = np.max(np.linalg.norm(bb - arm.backbone(q, 8), axis=-1))
    assert dev < 0.02 * sim.params.arm_length_m
    tol = 0.01 * sim.params.arm_length_m
    np.testing.assert_allclose(sim.midpoint(), arm.point(q, n_segments / 2), atol=tol)
    # world frame readout = base-frame readout moved by the base site pose
    world = sim.backbone(8, frame="world")
    np.testing.assert_allclose(sim.to_base(world), bb, atol=1e-12)


@pytest.mark.parametrize("n_per_link", [1, 4, 10])
def test_batched_backbones_equal_np_interp_bit_for_bit(n_per_link: int) -> None:
    """Backbones of a batch of states (what execute returns) are np.interp's, state by state, exactly."""
    rng = np.random.default_rng(n_per_link)
    polys = np.cumsum(rng.uniform(0.001, 0.01, (50, 3, 7, 3)) * rng.choice([-1, 1], (50, 3, 7, 3)), axis=2)
    gamma = np.arange(1, n_per_link + 1) / n_per_link
    batched = Simulation.backbone_from_polylines(polys, n_per_link)
    assert batched.shape == (50, 3 * n_per_link + 1, 3)
    for b, poly in zip(batched, polys, strict=True):
        seg = np.linalg.norm(np.diff(poly, axis=1), axis=-1)
        for i in range(3):
            f = np.concatenate([np.zeros(1), np.cumsum(seg[i])]) / np.sum(seg[i])
            ref = np.stack([np.interp(gamma, f, poly[i, :, c]) for c in range(3)], axis=1)
            np.testing.assert_array_equal(b[1 + i * n_per_link : 1 + (i + 1) * n_per_link], ref)
        assert np.all(b[0] == 0.0)
    sim = Simulation(params=ArmParams(n_segments=3, n_bodies=5))
    sim.set_pressures(_random_pressures(sim, rng))
    sim.step(100)
    np.testing.assert_array_equal(Simulation.backbone_from_polylines(sim._polylines()[None], n_per_link)[0],
                                  sim.backbone(n_per_link))


def test_rest_pose_is_the_straight_rest_configuration() -> None:
    sim = Simulation(params=ArmParams(gravity=False))
    np.testing.assert_allclose(sim.measured_q(), ContinuumArm(n_links=3).rest_q(), atol=1e-12)
    sim.step(100)
    np.testing.assert_allclose(sim.measured_q(), ContinuumArm(n_links=3).rest_q(), atol=1e-9)
    assert sim.time == pytest.approx(100 * sim.timestep)


def test_fit_q_inverts_the_forward_kinematics() -> None:
    arm = ContinuumArm(n_links=3)
    rng = np.random.default_rng(3)
    q = arm.rest_q() + rng.normal(0.0, 0.01, 9)
    np.testing.assert_allclose(fit_q(arm.link_frames(q)[0]), q, atol=1e-12)


@pytest.mark.parametrize("fraction", [0.25, 0.5, 1.0])
def test_pressure_to_bend_map_is_linear(fraction: float) -> None:
    p = ArmParams(n_segments=1, gravity=False)
    sim = Simulation(params=p)
    sim.set_pressures([[0.0, fraction * p.p_max_pa, 0.0]])
    assert sim.settle()
    beta = float(ContinuumArm(n_links=1).bends(sim.measured_q())[0])
    assert beta == pytest.approx(fraction * math.pi, rel=0.03)


def test_gravity_can_be_switched_off() -> None:
    assert np.all(Simulation(params=ArmParams(gravity=False)).model.opt.gravity == 0)
    on = Simulation(params=ArmParams(gravity=True))
    assert on.model.opt.gravity[2] == pytest.approx(-9.81)
    p = np.zeros((3, 3))
    p[0, 0] = on.params.p_max_pa  # bend segment 1 sideways: gravity then sags the rest of the arm
    on.set_pressures(p)
    on.settle()
    off = Simulation(params=ArmParams(gravity=False))
    off.set_pressures(p)
    off.settle()
    assert np.linalg.norm(on.tip() - off.tip()) > 0.01


def test_same_seed_same_trajectory() -> None:
    def run(seed: int) -> np.ndarray:
        sim = Simulation(params=ArmParams(n_segments=2, n_bodies=5), seed=seed, pressure_noise_pa=5e3)
        rng = np.random.default_rng(0)
        for _ in range(20):
            sim.set_pressures(_random_pressures(sim, rng))
            sim.step(10)
        return sim.data.qpos.copy()

    a, b, c = run(7), run(7), run(8)
    np.testing.assert_array_equal(a, b)
    assert np.max(np.abs(a - c)) > 1e-6


def test_hooks_run_before_every_step() -> None:
    calls: list[float] = []
    sim = Simulation(params=ArmParams(n_segments=1, n_bodies=5), hooks=[lambda m, d: calls.append(d.time)])
    sim.step(7)
    assert len(calls) == 7
    assert calls[0] == 0.0


def test_divergence_raises_with_time() -> None:
    sim = Simulation(params=ArmParams(n_segments=1, n_bodies=5))
    sim.step(10)
    sim.data.qvel[3] = np.nan
    with pytest.raises(SimulationDiverged) as err:
        sim.step(5)
    assert err.value.time_s >= 10 * sim.timestep - 1e-12
    assert "BADQVEL" in str(err.value) or "non-finite" in str(err.value)


@pytest.mark.parametrize("n_segments", [1, 2, 3])
@pytest.mark.parametrize("n_bodies", [5, 10])
def test_jamming_stiffens_at_least_five_fold(n_segments: int, n_bodies: int) -> None:
    sim = Simulation(params=ArmParams(n_segments=n_segments, n_bodies=n_bodies, gravity=False))
    pressures = _random_pressures(sim, np.random.default_rng(1), 0.2, 0.6)
    load = np.array([0.3, 0.0, 0.0])  # lateral tip load [N], in the base frame

    def deflection(jam: bool) -> float:
        sim.reset()
        sim.set_pressures(pressures)
        assert sim.settle()
        before = sim.tip()
        if jam:
            for i in range(1, n_segments + 1):
                sim.jam(i)
            sim.step(50)  # jamming holds the current shape under the current loads
            assert np.linalg.norm(sim.tip() - before) < 1e-5
        sim.set_tip_force(load)
        assert sim.settle(max_time_s=6.0)
        return float(np.linalg.norm(sim.tip() - before))

    free, jammed = deflection(False), deflection(True)
    assert free > 1e-3
    assert free / jammed >= 5.0
    assert sim.jammed().all()
    sim.unjam(1)
    assert not sim.jammed()[0]
    hinge = sim.model.joint("seg1/hinge_x1").id
    assert sim.model.jnt_stiffness[hinge] == pytest.approx(sim.params.hinge_stiffness_nm_per_rad)


def test_insertion_moves_the_base_along_the_mount_axis() -> None:
    sim = Simulation(params=ArmParams(n_segments=1, n_bodies=5))
    base0 = sim.data.site("base").xpos.copy()
    axis = sim.data.body("mount").xmat.reshape(3, 3)[:, 2]
    sim.set_insertion(0.1)
    sim.settle(max_time_s=2.0)
    assert sim.insertion_m == pytest.approx(0.1, abs=1e-3)
    np.testing.assert_allclose(sim.data.site("base").xpos - base0, 0.1 * axis, atol=1e-3)
    np.testing.assert_allclose(sim.measured_q(), [0.0, 0.0, 0.05], atol=2e-3)  # readouts move with the base
    with pytest.raises(ValueError, match="depth_m"):
        sim.set_insertion(1.0)
    fixed = Simulation(params=ArmParams(n_segments=1, n_bodies=5, base="none"))
    assert not fixed.has_insertion
    with pytest.raises(ValueError, match="insertion"):
        fixed.set_insertion(0.05)


def _arm_with_organ() -> mujoco.MjModel:
    """The arm hanging over a static box named organ_box with a touch plate_box sensor on its top."""
    p = ArmParams(n_segments=2, n_bodies=5, gravity=True)
    spec = build_arm_spec(p)
    top = p.mount_pos_m[2] - 2 * p.rest_length_m - 0.03  # a little below the straight arm's tip
    box = spec.worldbody.add_body(name="organ_box", pos=[0.0, 0.0, top - 0.02])
    box.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.05, 0.05, 0.02])
    box.add_site(name="plate_box_site", type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.05, 0.05, 0.021])
    spec.add_sensor(name="plate_box", type=mujoco.mjtSensor.mjSENS_TOUCH, objname="plate_box_site",
                    objtype=mujoco.mjtObj.mjOBJ_SITE)
    return spec.compile()


def test_contact_forces_report_organs_and_plates() -> None:
    assert Simulation(params=ArmParams(n_segments=1, n_bodies=5)).contact_forces() == {}
    sim = Simulation(_arm_with_organ(), params=ArmParams(n_segments=2, n_bodies=5, gravity=True))
    assert sim.organ_names() == ["organ_box"]
    assert sim.contact_forces() == {"organ_box": 0.0, "plate_box": 0.0}
    sim.set_insertion(0.06)  # push the tip 3 cm into the box
    sim.settle(max_time_s=1.5)
    forces = sim.contact_forces()
    assert forces["organ_box"] > 0.5
    assert forces["plate_box"] == pytest.approx(forces["organ_box"], rel=0.2)


def test_arm_found_under_an_attach_prefix() -> None:
    scene = mujoco.MjSpec()
    scene.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    scene.attach(build_arm_spec(ArmParams(n_segments=2, n_bodies=5)), prefix="arm/",
                 frame=scene.worldbody.add_frame())
    sim = Simulation(scene.compile())
    assert sim.prefix == "arm/"
    assert (sim.n_segments, sim.n_bodies) == (2, 5)
    sim.set_pressures(np.full((2, 3), 0.3 * sim.params.p_max_pa))
    sim.step(50)
    assert sim.measured_q()[2] > 0.05


@pytest.mark.parametrize(
    "pressures, match",
    [
        (np.zeros((2, 3)), "shape"),
        (np.zeros(8), "shape"),
        (np.full((3, 3), -1.0), r"\[0, p_max"),
        (np.full((3, 3), 3e5), r"\[0, p_max"),
        (np.full((3, 3), np.nan), "NaN"),
    ],
)
def test_bad_pressures_raise(pressures: np.ndarray, match: str) -> None:
    sim = Simulation(params=ArmParams(n_bodies=5))
    with pytest.raises(ValueError, match=match):
        sim.set_pressures(pressures)


def test_bad_arguments_raise() -> None:
    model = build_arm_spec(ArmParams(n_bodies=10)).compile()
    with pytest.raises(ValueError, match="n_bodies"):
        Simulation(model, params=ArmParams(n_bodies=5))
    with pytest.raises(ValueError, match="p_max"):
        Simulation(model, params=ArmParams(p_max_pa=1e5))
    sim = Simulation(model)
    with pytest.raises(ValueError, match="segment"):
        sim.jam(4)
    with pytest.raises(ValueError, match="n_per_link"):
        sim.backbone(0)
    with pytest.raises(ValueError, match="frame"):
        sim.backbone(5, frame="tip")
    with pytest.raises(ValueError, match="s must"):
        sim.point(3.5)
    with pytest.raises(ValueError, match="n must"):
        sim.step(-1)
    with pytest.raises(ValueError, match="no arm"):
        Simulation(mujoco.MjModel.from_xml_string("<mujoco><worldbody/></mujoco>"))
