"""The surgical scene: loading and stepping, trocar geometry, organ plates, pulsation, generated XML."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import mujoco
import numpy as np
import pytest

from stiffflop_mj.physics.arm_model import ArmParams
from stiffflop_mj.physics.mjspec import quiet_flex_warning
from stiffflop_mj.physics.organs import OrganParams, PulsatingOrgan
from stiffflop_mj.physics.scene import (
    GENERATED_HEADER,
    SceneParams,
    build_scene_spec,
    default_scene_path,
    load_scene_model,
    organ_names,
    scene_xml,
)

G = 9.81


def _compile(spec: mujoco.MjSpec) -> mujoco.MjModel:
    with quiet_flex_warning():
        return spec.compile()


def _data(model: mujoco.MjModel) -> mujoco.MjData:
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, model.key("home").id)
    mujoco.mj_forward(model, data)
    return data


def _run(model: mujoco.MjModel, data: mujoco.MjData, seconds: float, hooks=()) -> None:
    for _ in range(int(round(seconds / model.opt.timestep))):
        for hook in hooks:
            hook(model, data)
        mujoco.mj_step(model, data)


def _chamber_actuators(model: mujoco.MjModel) -> np.ndarray:
    return np.array([i for i in range(model.nu) if "/chamber" in model.actuator(i).name])


def _organ_mass(model: mujoco.MjModel, organ: str) -> float:
    body = model.body(organ).id
    return float(sum(model.body_mass[b] for b in range(model.nbody) if model.body_parentid[b] == body))


@pytest.fixture(scope="module")
def scene_model() -> mujoco.MjModel:
    return load_scene_model()


@pytest.mark.parametrize(
    ("n_segments", "n_bodies", "timestep_s"),
    [(1, 5, None), (2, 5, None), (3, 5, None), (1, 10, None), (2, 10, None), (3, 10, None), (3, 10, 0.004),
     (3, 10, 0.008)],
)
def test_scene_simulates_one_second_of_random_pressures(n_segments: int, n_bodies: int,
                                                        timestep_s: float | None) -> None:
    model = load_scene_model(ArmParams(n_segments=n_segments, n_bodies=n_bodies),
                             SceneParams(timestep_s=timestep_s))
    assert model.opt.timestep == (ArmParams().timestep_s if timestep_s is None else timestep_s)
    data = _data(model)
    rng = np.random.default_rng(n_segments * 10 + n_bodies)
    chambers = _chamber_actuators(model)
    assert chambers.size == 3 * n_segments
    hook = PulsatingOrgan(model, "balloon", seed=3)
    insertion = model.actuator("insertion").id
    steps_per_change = int(round(0.1 / model.opt.timestep))
    n_steps = int(round(1.0 / model.opt.timestep))
    lo, hi = model.actuator_ctrlrange[chambers].T
    for i in range(n_steps):
        if i % steps_per_change == 0:
            data.ctrl[chambers] = rng.uniform(lo, hi)
            data.ctrl[insertion] = rng.uniform(*model.actuator_ctrlrange[insertion])
        hook(model, data)
        mujoco.mj_step(model, data)
    assert data.time == pytest.approx(1.0)
    assert [w.number for w in data.warning] == [0] * len(data.warning)
    assert np.all(np.isfinite(data.qpos)) and np.all(np.isfinite(data.qvel))


def test_scene_contents(scene_model: mujoco.MjModel) -> None:
    m = scene_model
    assert m.opt.integrator == mujoco.mjtIntegrator.mjINT_DISCRETE
    names = organ_names(SceneParams())
    assert len(names) >= 2
    for name in names:
        f = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_FLEX, name)
        assert f >= 0 and m.body(name).id > 0
        assert m.flex_dim[f] == 3 and m.flex_interp[f] == 1 and m.flex_nodenum[f] == 8  # trilinear
        adr = m.flex_stiffnessadr[f]
        assert np.abs(m.flex_stiffness[adr : adr + 24 * 24]).max() > 0  # elasticity is present
        plate = "plate_" + name[len("organ_"):]
        sensor = m.sensor(plate)
        assert sensor.type[0] == mujoco.mjtSensor.mjSENS_TOUCH
        assert m.site_bodyid[sensor.objid[0]] == m.body(plate).id
    for cam in ("overview", "side", "tip"):
        assert m.camera(cam).id >= 0
    assert m.cam_bodyid[m.camera("tip").id] == m.site_bodyid[m.site("tip").id]
    assert m.nlight >= 3
    assert (m.vis.global_.offwidth, m.vis.global_.offheight) == SceneParams().offscreen_size_px
    # The arm's collision geoms and the trocar staves collide with each other.
    arm_geom = m.geom("seg1/disk1_collision").id
    stave = m.geom("trocar_stave0").id
    assert (m.geom_contype[arm_geom] & m.geom_conaffinity[stave]) or (
        m.geom_contype[stave] & m.geom_conaffinity[arm_geom]
    )
    # The keyframe covers the organs' node dofs, at rest.
    assert m.key_qpos.shape[1] == m.nq


def test_insertion_slide_runs_along_the_trocar_axis() -> None:
    sp = SceneParams()
    arm = ArmParams(gravity=False)
    model = load_scene_model(arm, sp)
    data = _data(model)
    axis, port = sp.port_axis, sp.port_center_m
    ins = model.joint("insertion")
    np.testing.assert_allclose(data.xaxis[ins.id], axis, atol=1e-12)
    for depth in (0.0, 0.05, 0.1, 0.2):
        data.qpos[ins.qposadr[0]] = depth
        mujoco.mj_forward(model, data)
        # At insertion 0 the tip is at the outer mouth of the cannula; it then advances along the axis.
        expected = port + (depth - 0.5 * sp.trocar_length_m) * axis
        np.testing.assert_allclose(data.site("tip").xpos, expected, atol=1e-9)
        # The straight arm passes through the ring without touching it.
        trocar = model.body("trocar").id
        touching = [c for c in data.contact[: data.ncon] if trocar in (model.geom_bodyid[c.geom[0]],
                                                                         model.geom_bodyid[c.geom[1]])]
        assert not touching


def test_trocar_ring_holds_the_arm_laterally() -> None:
    sp = SceneParams()
    model = load_scene_model(ArmParams(), sp)
    data = _data(model)
    depth = 0.12
    data.ctrl[model.actuator("insertion").id] = depth
    data.qpos[model.joint("insertion").qposadr[0]] = depth
    tip_body = model.site_bodyid[model.site("tip").id]
    data.xfrc_applied[tip_body, :3] = [0.0, 1.0, 0.0]  # push the tip sideways
    _run(model, data, 0.6)
    assert [w.number for w in data.warning] == [0] * len(data.warning)
    trocar = model.body("trocar").id
    touching = [c for c in data.contact[: data.ncon] if trocar in (model.geom_bodyid[c.geom[0]],
                                                                     model.geom_bodyid[c.geom[1]])]
    assert touching, "the pushed arm should lean on the cannula"
    # Disks inside the cannula stay within it (small contact penetration allowed).
    rel = data.xpos[1:] - sp.port_center_m
    along = rel @ sp.port_axis
    radial = np.linalg.norm(rel - np.outer(along, sp.port_axis), axis=1)
    disks = np.array([model.body(i).name.startswith("seg") for i in range(1, model.nbody)])
    inside = disks & (np.abs(along) < 0.5 * sp.trocar_length_m)
    assert inside.any()
    radius = model.geom_size[model.geom("seg1/disk1_collision").id, 0]
    limit = radius + sp.trocar_clearance_m
    assert radial[inside].max() + radius < limit + 0.002


def _scene_with_probe(above: str, gap_m: float = 0.004) -> tuple[mujoco.MjModel, float]:
    sp = SceneParams()
    organ = sp.organ(above)
    spec = build_scene_spec(ArmParams(), sp)
    top = sp.plate_thickness_m + 2 * organ.radii_m[2] + 2 * organ.vertex_radius_m
    probe = spec.worldbody.add_body(name="probe", pos=[*organ.center_xy_m, top + 0.01 + gap_m])
    probe.add_joint(name="probe", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[0, 0, 1], damping=2.0)
    probe_mass = 0.01
    probe.add_geom(name="probe", type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[0.01, 0, 0])
    probe.mass, probe.inertia, probe.explicitinertial = probe_mass, [4e-7] * 3, True
    for key in spec.keys:
        key.qpos = [*key.qpos, 0.0]
        key.qvel = [*key.qvel, 0.0]
    return _compile(spec), probe_mass


def test_plate_reads_organ_weight_then_a_push() -> None:
    model, probe_mass = _scene_with_probe("liver")
    data = _data(model)
    data.qfrc_applied[model.joint("probe").dofadr[0]] = probe_mass * G  # hold the probe up
    _run(model, data, 0.5)
    rest = {o: float(data.sensor("plate_" + o).data[0]) for o in ("liver", "balloon")}
    for organ, value in rest.items():  # oracle: each organ rests with its full weight on its plate
        assert value == pytest.approx(_organ_mass(model, "organ_" + organ) * G, rel=0.03)
    push_n = 1.5
    data.qfrc_applied[model.joint("probe").dofadr[0]] = -push_n
    _run(model, data, 0.6)
    assert [w.number for w in data.warning] == [0] * len(data.warning)
    pushed = float(data.sensor("plate_liver").data[0])
    # Static equilibrium: the plate carries the organ's weight plus the probe's push and weight.
    assert pushed - rest["liver"] == pytest.approx(push_n + probe_mass * G, rel=0.05)
    assert float(data.sensor("plate_balloon").data[0]) == pytest.approx(rest["balloon"], rel=0.03)


def test_arm_inserted_onto_the_liver_loads_its_plate(scene_model: mujoco.MjModel) -> None:
    m = scene_model
    data = _data(m)
    _run(m, data, 0.2)
    rest = float(data.sensor("plate_liver").data[0])
    insertion = m.actuator("insertion").id
    for depth in np.linspace(0.0, 0.16, 50):  # insert slowly along the trocar axis, onto the liver
        data.ctrl[insertion] = depth
        _run(m, data, 0.01)
    _run(m, data, 0.4)
    assert [w.number for w in data.warning] == [0] * len(data.warning)
    liver = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_FLEX, "organ_liver")
    arm_bodies = {i for i in range(m.nbody) if m.body(i).name.startswith("seg")}
    arm_on_liver = [
        c for c in data.contact[: data.ncon]
        if liver in (int(c.flex[0]), int(c.flex[1]))
        and any(g >= 0 and m.geom_bodyid[g] in arm_bodies for g in c.geom)
    ]
    assert arm_on_liver, "the inserted arm should press on the liver"
    assert float(data.sensor("plate_liver").data[0]) > rest + 0.1


def test_trilinear_interpolation_assumed_by_the_pulsation(scene_model: mujoco.MjModel) -> None:
    m = scene_model
    data = _data(m)
    hook = PulsatingOrgan(m, "organ_balloon", seed=0)
    nodes = data.xpos[hook._node_bodies]
    np.testing.assert_allclose(hook._weights @ nodes, data.flexvert_xpos[hook._verts], atol=1e-12)


def test_pressure_forces_are_the_gradient_of_p_times_volume(scene_model: mujoco.MjModel) -> None:
    """Virtual work: sum_n F_n . dX_n = p dV for any small node displacement (central differences)."""
    m = scene_model
    data = _data(m)
    hook = PulsatingOrgan(m, "balloon", seed=0)
    p = 800.0
    forces = hook.nodal_forces(data, p)
    np.testing.assert_allclose(forces.sum(axis=0), 0.0, atol=1e-9 * np.abs(forces).max())
    qadr = np.array([m.jnt_qposadr[m.body_jntadr[b] + i] for b in hook._node_bodies for i in range(3)])
    rng = np.random.default_rng(0)
    q0 = data.qpos.copy()
    for _ in range(3):
        dx = rng.normal(size=(8, 3)) * 1e-6
        vols = []
        for sign in (1.0, -1.0):
            data.qpos[:] = q0
            data.qpos[qadr] += sign * dx.ravel()
            mujoco.mj_forward(m, data)
            vols.append(hook.volume_m3(data))
        assert float(np.sum(forces * dx)) == pytest.approx(p * (vols[0] - vols[1]) / 2, rel=1e-6)
    data.qpos[:] = q0
    mujoco.mj_forward(m, data)
    hook(m, data)
    np.testing.assert_allclose(data.xfrc_applied[hook._node_bodies, :3],
                               hook.nodal_forces(data, hook.pressure_pa(data.time)))


def test_the_hook_applies_the_nodal_forces_of_its_pressure_exactly(scene_model: mujoco.MjModel) -> None:
    """The hook's buffered cross products are ``_cross``'s, operation for operation: equal bit for bit."""
    m = scene_model
    data = _data(m)
    hook = PulsatingOrgan(m, "balloon", seed=0)
    rng = np.random.default_rng(1)
    for _ in range(5):
        data.flexvert_xpos[hook._verts] += rng.normal(scale=1e-3, size=data.flexvert_xpos[hook._verts].shape)
        data.time += 0.1
        hook(m, data)
        p = hook.pressure_pa(float(data.time))
        expected = (p / 6.0) * (hook._node_tri @ hook._cross(data.flexvert_xpos[hook._verts]))
        assert np.array_equal(data.xfrc_applied[hook._node_bodies, :3], expected)
        assert not data.xfrc_applied[hook._node_bodies, 3:].any()
    other = _data(m)  # a second MjData: the hook rebinds its views
    hook(m, other)
    assert np.array_equal(other.xfrc_applied[hook._node_bodies, :3], hook.nodal_forces(other, hook.pressure_pa(0.0)))


def test_pulsation_is_seeded_smooth_and_inflates(scene_model: mujoco.MjModel) -> None:
    m = scene_model
    t = np.linspace(0.0, 20.0, 2001)
    a, b = PulsatingOrgan(m, "balloon", seed=7), PulsatingOrgan(m, "balloon", seed=7)
    c = PulsatingOrgan(m, "balloon", seed=8)
    pa = a.pressure_pa(t)
    # Same seed, same signal, whatever order the times are asked in; another seed differs.
    np.testing.assert_array_equal(pa, b.pressure_pa(t[::-1])[::-1])
    assert np.abs(pa - c.pressure_pa(t)).max() > 0.2 * a.max_pressure_pa
    assert pa.min() >= a.min_pressure_pa and pa.max() <= a.max_pressure_pa
    assert pa.max() - pa.min() > 0.5 * (a.max_pressure_pa - a.min_pressure_pa)
    assert np.abs(np.diff(pa)).max() < 0.1 * a.max_pressure_pa  # smooth at 10 ms sampling

    def run(seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        data = _data(m)
        hook = PulsatingOrgan(m, "balloon", seed=seed)
        vols, ps = [], []
        for _ in range(30):
            _run(m, data, 0.05, hooks=(hook,))
            vols.append(hook.volume_m3(data))
            ps.append(hook.pressure_pa(data.time))
        assert [w.number for w in data.warning] == [0] * len(data.warning)
        return data.qpos.copy(), np.array(vols), np.array(ps)

    q1, v1, p1 = run(7)
    q2, _, _ = run(7)
    q3, _, _ = run(8)
    np.testing.assert_allclose(q1, q2, rtol=0, atol=1e-12)
    assert np.abs(q1 - q3).max() > 1e-4
    # The organ's volume follows the pressure (inflating and deflating by several percent).
    assert np.corrcoef(v1, p1)[0, 1] > 0.7
    assert v1.max() / v1.min() > 1.05


def test_committed_scene_xml_is_regenerated_identically() -> None:
    committed = default_scene_path().read_text()
    assert GENERATED_HEADER in committed.splitlines()[1]
    assert scene_xml() == committed, "models/scene.xml is stale: run `python -m stiffflop_mj.physics.scene`"


def test_regeneration_command_writes_the_committed_scene(tmp_path: Path) -> None:
    from stiffflop_mj.physics.scene import main

    out = tmp_path / "models" / "scene.xml"
    assert main(["--out", str(out)]) == 0
    assert out.read_text() == default_scene_path().read_text()


def test_committed_scene_xml_loads_like_the_spec(scene_model: mujoco.MjModel) -> None:
    with quiet_flex_warning():
        loaded = mujoco.MjModel.from_xml_path(str(default_scene_path()))
    for attr in ("nq", "nv", "nu", "nbody", "ngeom", "nflex", "nflexvert", "nsensor", "ncam", "nlight"):
        assert getattr(loaded, attr) == getattr(scene_model, attr), attr
    np.testing.assert_allclose(loaded.body_pos, scene_model.body_pos, atol=1e-6)  # XML: 6 digits


def test_bad_parameters_raise_value_error(scene_model: mujoco.MjModel) -> None:
    with pytest.raises(ValueError, match="port_tilt_rad"):
        SceneParams(port_tilt_rad=math.radians(80))
    with pytest.raises(ValueError, match="timestep_s"):
        SceneParams(timestep_s=0.0)
    with pytest.raises(ValueError, match="cavity_height_m"):
        SceneParams(cavity_height_m=-0.1)
    with pytest.raises(ValueError, match="pulsating"):
        SceneParams(pulsating="heart")
    with pytest.raises(ValueError, match="organs"):
        SceneParams(organs=(OrganParams("a", (0.0, 0.0), (0.02, 0.02, 0.02)),) * 2, pulsating=None)
    with pytest.raises(ValueError, match="fit"):
        SceneParams(organs=(OrganParams("a", (0.3, 0.0), (0.02, 0.02, 0.02)),), pulsating=None)
    with pytest.raises(ValueError, match="count"):
        OrganParams("a", (0.0, 0.0), (0.02, 0.02, 0.02), count=(4, 5, 5))
    with pytest.raises(ValueError, match="radii_m"):
        OrganParams("a", (0.0, 0.0), (0.02, -0.02, 0.02))
    with pytest.raises(ValueError, match="poisson"):
        OrganParams("a", (0.0, 0.0), (0.02, 0.02, 0.02), poisson=0.5)
    with pytest.raises(ValueError, match="organ_name"):
        PulsatingOrgan(scene_model, "spleen", seed=0)
    with pytest.raises(ValueError, match="max_pressure_pa"):
        PulsatingOrgan(scene_model, "balloon", seed=0, min_pressure_pa=10.0, max_pressure_pa=5.0)
    with pytest.raises(ValueError, match="seed"):
        PulsatingOrgan(scene_model, "balloon", seed=1.5)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="t:"):
        PulsatingOrgan(scene_model, "balloon", seed=0).pressure_pa(-1.0)
    with pytest.raises(ValueError, match="scene_params"):
        build_scene_spec(ArmParams(), replace)  # type: ignore[arg-type]


def test_pulsating_organ_as_a_simulation_hook(scene_model: mujoco.MjModel) -> None:
    from stiffflop_mj.physics.sim import Simulation

    hook = PulsatingOrgan(scene_model, "balloon", seed=5)
    sim = Simulation(scene_model, hooks=(hook,))
    assert set(organ_names(SceneParams())) <= set(sim.organ_names())
    v0 = hook.volume_m3(sim.data)
    sim.step(round(0.4 / sim.timestep))
    forces = sim.contact_forces()
    # Both plates carry their organ's weight; the arm, outside the cavity, touches nothing.
    for organ in ("liver", "balloon"):
        weight = _organ_mass(scene_model, "organ_" + organ) * G
        assert forces["plate_" + organ] == pytest.approx(weight, rel=0.1)
        assert forces["organ_" + organ] == 0.0
    assert hook.volume_m3(sim.data) != pytest.approx(v0, rel=1e-3)  # the hook ran inside sim.step


def test_tethered_organs_stay_in_place_without_gravity() -> None:
    model = load_scene_model(ArmParams(gravity=False), SceneParams(organ_tether_n_per_m=50.0))
    assert not np.any(model.opt.gravity)
    data = _data(model)
    hook = PulsatingOrgan(model, "balloon", seed=1)
    nodes = np.array([b for b in range(model.nbody) if model.body(b).name.startswith("organ_")
                      and model.body_parentid[b] != 0])
    start = data.xpos[nodes].copy()
    insertion = model.actuator("insertion").id
    for depth in np.linspace(0.0, 0.17, 50):  # the straight arm is pushed onto the liver
        data.ctrl[insertion] = depth
        _run(model, data, 0.02, hooks=(hook,))
    assert [w.number for w in data.warning] == [0] * len(data.warning)
    moved = np.linalg.norm(data.xpos[nodes] - start, axis=1)
    assert moved.max() < 0.01  # held by the tethers (untethered they are pushed ~9 cm away here)
    with pytest.raises(ValueError, match="organ_tether_n_per_m"):
        SceneParams(organ_tether_n_per_m=-1.0)


# --------------------------------------------------------------------------------------------------
# Collision geometry of the scene (what keeps it fast without changing the contact surfaces)
# --------------------------------------------------------------------------------------------------
def _arm_collision_geoms(model: mujoco.MjModel) -> list[int]:
    return [g for g in range(model.ngeom) if model.geom(g).name.endswith("_collision")]


@pytest.mark.parametrize(("n_bodies", "stride"), [(10, 2), (5, 1)])
def test_arm_collision_capsules_cover_the_disk_spheres(n_bodies: int, stride: int) -> None:
    arm = ArmParams(n_bodies=n_bodies, gravity=False)
    model = load_scene_model(arm, SceneParams())
    geoms = _arm_collision_geoms(model)
    assert len(geoms) == arm.n_segments * n_bodies // stride
    radius = 0.5 * arm.diameter_m
    np.testing.assert_allclose(model.geom_size[geoms, 0], radius)
    expected = mujoco.mjtGeom.mjGEOM_CAPSULE if stride > 1 else mujoco.mjtGeom.mjGEOM_SPHERE
    assert all(model.geom_type[g] == expected for g in geoms)
    if stride == 1:
        return
    # Oracle: the capsule on disk k runs from disk k's centre to disk k+1's centre, and for any bend and
    # elongation disk k+1's centre stays on the capsule's axis (at or beyond its end: slides only lengthen).
    data = mujoco.MjData(model)
    rng = np.random.default_rng(4)
    arm_joints = [j for j in range(model.njnt) if model.joint(j).name.startswith("seg")]
    for trial in range(3):
        mujoco.mj_resetData(model, data)
        for j in arm_joints:
            adr = model.jnt_qposadr[j]
            if model.jnt_type[j] == mujoco.mjtJoint.mjJNT_SLIDE:
                data.qpos[adr] = 0.0 if trial == 0 else rng.uniform(0.0, 0.8 * arm.ds_m)
            else:
                data.qpos[adr] = 0.0 if trial == 0 else rng.uniform(-0.3, 0.3)
        mujoco.mj_forward(model, data)
        for g in geoms:
            body = int(model.geom_bodyid[g])
            nxt = next(b for b in range(model.nbody) if model.body_parentid[b] == body)
            axis = data.geom_xmat[g].reshape(3, 3)[:, 2]
            half = model.geom_size[g, 1]
            start = data.geom_xpos[g] - half * axis
            np.testing.assert_allclose(start, data.xpos[body], atol=1e-12)
            rel = data.xpos[nxt] - start
            along = rel @ axis
            np.testing.assert_allclose(rel - along * axis, 0.0, atol=1e-12)
            assert along == pytest.approx(2 * half, abs=1e-12) if trial == 0 else along >= 2 * half - 1e-12


def test_contact_filtering_between_arm_organs_plates_and_walls(scene_model: mujoco.MjModel) -> None:
    m = scene_model

    def collide(type_a, aff_a, type_b, aff_b) -> bool:
        return bool((type_a & aff_b) or (type_b & aff_a))

    organs = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_FLEX, n) for n in organ_names(SceneParams())]
    arm = m.geom("seg1/disk1_collision").id

    def geom(name: str) -> tuple[int, int]:
        g = m.geom(name).id
        return int(m.geom_contype[g]), int(m.geom_conaffinity[g])

    arm_bits = (int(m.geom_contype[arm]), int(m.geom_conaffinity[arm]))
    for i, f in enumerate(organs):
        organ_bits = (int(m.flex_contype[f]), int(m.flex_conaffinity[f]))
        own = SceneParams().organs[i].name
        assert collide(*organ_bits, *arm_bits)
        assert collide(*organ_bits, *geom(f"plate_{own}_top")) and not collide(*organ_bits, *geom(f"plate_{own}"))
        for other in SceneParams().organs:
            if other.name != own:
                assert not collide(*organ_bits, *geom(f"plate_{other.name}_top"))
        for wall in ("px", "nx", "py", "ny"):
            assert collide(*organ_bits, *geom(f"wallplane_{wall}"))
            assert not collide(*organ_bits, *geom(f"wall_{wall}"))
            assert collide(*arm_bits, *geom(f"wall_{wall}"))
            assert not collide(*arm_bits, *geom(f"wallplane_{wall}"))
        assert collide(*organ_bits, *geom("floor"))
        for g in organs:
            assert collide(*organ_bits, int(m.flex_contype[g]), int(m.flex_conaffinity[g]))
    for name in ("plate_liver", "plate_balloon", "floor", "trocar_stave0"):
        assert collide(*arm_bits, *geom(name))
    for name in ("plate_liver_top", "plate_balloon_top"):
        assert not collide(*arm_bits, *geom(name))


def test_resting_and_wall_contacts_are_one_per_vertex() -> None:
    """Against planes a flex collides vertex by vertex: no duplicated contacts (one per element) at a vertex."""
    sp = SceneParams()
    balloon = sp.organ("balloon")
    half_y = 0.5 * sp.cavity_size_m[1]
    # Put the balloon right next to the front wall (its plate's plane extends there) and let it settle.
    moved = replace(balloon, center_xy_m=(balloon.center_xy_m[0], -half_y + balloon.radii_m[1] + 0.0025))
    organs = tuple(moved if o.name == "balloon" else o for o in sp.organs)
    spec = build_scene_spec(ArmParams(), replace(sp, organs=organs, plate_margin=1.0))
    model = _compile(spec)
    data = _data(model)
    flex = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_FLEX, "organ_balloon")
    wall = model.geom("wallplane_ny").id
    model.opt.gravity[:] = [0.0, -3.0, -G]  # lean it on the wall too
    _run(model, data, 0.4)
    assert [w.number for w in data.warning] == [0] * len(data.warning)
    contacts = [c for c in data.contact[: data.ncon] if flex in (int(c.flex[0]), int(c.flex[1]))]
    by_geom: dict[int, list] = {}
    for c in contacts:
        by_geom.setdefault(int(max(c.geom)), []).append(c)
    assert set(by_geom) == {wall, model.geom("plate_balloon_top").id}
    for cons in by_geom.values():
        verts = [int(max(c.vert)) for c in cons]
        assert min(verts) >= 0 and len(set(verts)) == len(verts)
    # The plate still reads the balloon's weight (the wall carries the sideways push, no friction needed).
    weight = _organ_mass(model, "organ_balloon") * G
    assert float(data.sensor("plate_balloon").data[0]) == pytest.approx(weight, rel=0.05)


def test_scene_solver_options(scene_model: mujoco.MjModel) -> None:
    assert scene_model.opt.tolerance == SceneParams().solver_tolerance
    assert scene_model.opt.jacobian == mujoco.mjtJacobian.mjJAC_DENSE
    with pytest.raises(ValueError, match="solver_tolerance"):
        SceneParams(solver_tolerance=0.0)
    with pytest.raises(ValueError, match="arm_capsule_length_m"):
        SceneParams(arm_capsule_length_m=-0.01)


def test_scene_for_task_puts_the_organ_below_the_deepest_point() -> None:
    """A vertical port with the base at the cannula's inner mouth; the liver under the deepest task point,
    its collision surface ``clearance`` below the arm's there; bad input is refused."""
    from stiffflop_mj.physics.scene import scene_for_task
    from stiffflop_mj.physics.sim import Simulation

    params = ArmParams(base="insertion")
    radius = 0.5 * params.diameter_m
    points = np.array([[0.0, 0.0, 0.10], [0.03, 0.02, 0.16], [0.01, 0.05, 0.12]])
    sp = scene_for_task(points, arm_radius_m=radius, clearance_m=0.01)
    model = load_scene_model(params, sp)
    sim = Simulation(model, params=params)
    depth = 0.5 * sp.trocar_length_m
    sim.data.qpos[model.jnt_qposadr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, "insertion")]] = depth
    mujoco.mj_forward(model, sim.data)
    base, R = sim._base_frame()
    np.testing.assert_allclose(base, sp.port_center_m + depth * np.array([0.0, 0.0, -1.0]), atol=1e-9)
    np.testing.assert_allclose(R[:, 2], [0.0, 0.0, -1.0], atol=1e-9)  # the arm hangs along gravity
    deep = base + R @ points[1]
    liver = sp.organ("liver")
    np.testing.assert_allclose(deep[:2], liver.center_xy_m, atol=1e-9)
    flex = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_FLEX, "organ_liver")
    adr, num = model.flex_vertadr[flex], model.flex_vertnum[flex]
    top = sim.data.flexvert_xpos[adr : adr + num, 2].max() + liver.vertex_radius_m
    assert (deep[2] - radius) - top == pytest.approx(0.01, abs=1e-6)
    with pytest.raises(ValueError, match="points_base_m"):
        scene_for_task(np.zeros((2, 2)), arm_radius_m=radius)
    with pytest.raises(ValueError, match="arm_radius_m"):
        scene_for_task(points, arm_radius_m=-1.0)
    with pytest.raises(ValueError, match="clearance_m"):
        scene_for_task(points, arm_radius_m=radius, clearance_m="wide")
    with pytest.raises(ValueError, match="clearance_m"):
        scene_for_task(points, arm_radius_m=radius, clearance_m=True)
    assert scene_for_task(points, arm_radius_m=np.float32(radius)).cavity_height_m == pytest.approx(sp.cavity_height_m)
    with pytest.raises(ValueError, match="outside the cavity"):
        scene_for_task(points + [0.5, 0.0, 0.0], arm_radius_m=radius)
