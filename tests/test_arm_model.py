"""The MjSpec arm builder: structure, names, calibration, generated XML, validation."""

from __future__ import annotations

import math
from pathlib import Path

import mujoco
import numpy as np
import pytest

from stiffflop_mj.physics.arm_model import (
    GENERATED_HEADER,
    ArmParams,
    arm_xml,
    build_arm_spec,
    default_arm_path,
    joint_names,
    main,
)

ROOT = Path(__file__).resolve().parents[1]


def _settle(params: ArmParams, ctrl: np.ndarray, seconds: float = 1.0
            ) -> tuple[mujoco.MjModel, mujoco.MjData]:
    model = build_arm_spec(params).compile()
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, model.key("home").id)
    data.ctrl[: len(ctrl)] = ctrl
    mujoco.mj_step(model, data, nstep=int(seconds / model.opt.timestep))
    assert all(w.number == 0 for w in data.warning)
    return model, data


@pytest.mark.parametrize("n_segments", [1, 2, 3])
@pytest.mark.parametrize("n_bodies", [5, 10])
@pytest.mark.parametrize("base", ["insertion", "none"])
def test_structure_and_names(n_segments: int, n_bodies: int, base: str) -> None:
    p = ArmParams(n_segments=n_segments, n_bodies=n_bodies, base=base)
    model = build_arm_spec(p).compile()
    ins = 1 if base == "insertion" else 0
    assert model.nv == n_segments * (3 * n_bodies - 1) + ins
    assert model.nu == 3 * n_segments + ins
    assert model.ntendon == 3 * n_segments
    for i in range(1, n_segments + 1):
        model.site(f"seg{i}_end")
        for k in range(1, n_bodies + 1):
            model.body(f"seg{i}/disk{k}")
        for j in range(1, 4):
            model.actuator(f"seg{i}/chamber{j}")
        for name in joint_names(p, i):
            model.joint(name)
    model.site("tip")
    model.site("base")
    model.key("home")
    if base == "insertion":
        model.joint("insertion")
        model.actuator("insertion")
    arm_mass = model.body_mass[[model.body(f"seg{i}/disk{k}").id for i in range(1, n_segments + 1)
                                for k in range(1, n_bodies + 1)]].sum()
    assert arm_mass == pytest.approx(n_segments * p.mass_per_segment_kg)
    # Series springs: N hinges give the segment bend stiffness, N-1 slides its axial stiffness.
    hinge = model.joint("seg1/hinge_x1").id
    slide = model.joint("seg1/slide2").id
    assert 1.0 / (1.0 / model.jnt_stiffness[hinge] * n_bodies) == pytest.approx(p.bend_stiffness_nm_per_rad)
    assert model.jnt_stiffness[slide] / (n_bodies - 1) == pytest.approx(p.axial_stiffness_n_per_m)


def test_calibration_formulas() -> None:
    p = ArmParams()
    # one chamber at p_max: moment A r p_max bends by max_bend; three: force 3 A p_max elongates by 80 %
    moment = p.chamber_area_m2 * p.chamber_radius_m * p.p_max_pa
    assert moment / p.bend_stiffness_nm_per_rad == pytest.approx(math.pi)
    force = 3 * p.chamber_area_m2 * p.p_max_pa
    assert force / p.axial_stiffness_n_per_m == pytest.approx(0.8 * p.rest_length_m)


@pytest.mark.parametrize("n_bodies", [5, 10])
def test_one_chamber_bends_180_degrees(n_bodies: int) -> None:
    p = ArmParams(n_segments=1, n_bodies=n_bodies, gravity=False)
    model, data = _settle(p, np.array([p.p_max_pa, 0.0, 0.0]))
    base_z = data.site("base").xmat.reshape(3, 3)[:, 2]
    end_z = data.site("seg1_end").xmat.reshape(3, 3)[:, 2]
    bend = math.degrees(math.acos(np.clip(base_z @ end_z, -1, 1)))
    assert bend >= 170.0
    # it bends away from chamber 1 (at +x of the base frame)
    rel = data.site("base").xmat.reshape(3, 3).T @ (data.site("seg1_end").xpos - data.site("base").xpos)
    assert rel[0] < -0.5 * p.rest_length_m


@pytest.mark.parametrize("n_segments", [1, 3])
def test_three_chambers_elongate_80_percent(n_segments: int) -> None:
    p = ArmParams(n_segments=n_segments, gravity=False)
    model, data = _settle(p, np.full(3 * n_segments, p.p_max_pa))
    length = np.linalg.norm(data.site("tip").xpos - data.site("base").xpos)
    elongation = length / p.arm_length_m - 1.0
    assert elongation >= 0.75
    assert elongation == pytest.approx(0.8, abs=0.02)


def test_committed_xml_matches_regeneration() -> None:
    committed = (ROOT / "models" / "stiffflop_arm.xml").read_text()
    assert GENERATED_HEADER in committed.splitlines()[1]
    assert committed == arm_xml(), "models/stiffflop_arm.xml is stale: python -m stiffflop_mj.physics.arm_model"
    assert default_arm_path().read_text() == committed


def test_regeneration_command_writes_the_committed_xml(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "models" / "arm.xml"
    assert main(["--write", str(out)]) == 0
    assert out.read_text() == default_arm_path().read_text()
    assert str(out) in capsys.readouterr().out


def test_xml_round_trip_and_attach() -> None:
    model = mujoco.MjModel.from_xml_string(arm_xml())
    direct = build_arm_spec().compile()
    assert (model.nq, model.nv, model.nu, model.nbody) == (direct.nq, direct.nv, direct.nu, direct.nbody)
    np.testing.assert_allclose(model.body_mass, direct.body_mass, rtol=1e-5)  # XML keeps 6 digits
    np.testing.assert_allclose(model.jnt_stiffness, direct.jnt_stiffness, rtol=1e-5)
    scene = mujoco.MjSpec()
    scene.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    frame = scene.worldbody.add_frame(pos=[0.0, 0.0, 0.1])
    scene.attach(build_arm_spec(), prefix="arm/", frame=frame)  # same integrator: no attach conflict
    attached = scene.compile()
    assert attached.nv == direct.nv
    attached.site("arm/tip")
    attached.actuator("arm/seg3/chamber3")


def test_pressure_lag_uses_actuator_dynamics() -> None:
    p = ArmParams(n_segments=1, pressure_timeconst_s=0.05, gravity=False)
    model = build_arm_spec(p).compile()
    assert model.na == 3
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, 0)
    data.ctrl[0] = p.p_max_pa
    mujoco.mj_step(model, data, nstep=int(0.05 / model.opt.timestep))
    assert data.act[0] == pytest.approx(p.p_max_pa * (1 - math.exp(-1)), rel=0.02)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"n_bodies": 1},
        {"n_segments": 0},
        {"rest_length_m": -0.05},
        {"chamber_area_m2": 0.0},
        {"p_max_pa": -1.0},
        {"relaxation_time_s": -0.1},
        {"max_elongation": 0.0},
        {"jam_factor": 0.5},
        {"pressure_timeconst_s": -1.0},
        {"base": "sixdof"},
        {"chamber_radius_m": 0.02},
        {"timestep_s": float("nan")},
        {"insertion_range_m": (0.1, 0.0)},
        {"gravity": "no"},
        {"n_segments": True},
        {"rest_length_m": True},
        {"mount_quat": (float("nan"), 1.0, 0.0, 0.0)},
        {"mount_pos_m": "abc"},
        {"pressure_timeconst_s": "a"},
    ],
)
def test_bad_parameters_raise(kwargs: dict) -> None:
    name = next(iter(kwargs))
    with pytest.raises(ValueError, match=name):
        ArmParams(**kwargs)


def test_build_rejects_wrong_type() -> None:
    with pytest.raises(ValueError, match="ArmParams"):
        build_arm_spec({"n_segments": 3})  # type: ignore[arg-type]


def test_params_for_an_analytic_arm_round_trip():
    from stiffflop_mj.kinematics.arm import ContinuumArm
    from stiffflop_mj.physics.arm_model import ArmParams

    arm = ContinuumArm(n_links=2, rest_length_m=0.04, max_elongation=0.6, max_bend_rad=2.5)
    p = ArmParams.for_arm(arm, n_bodies=5, gravity=False)
    assert p.arm == arm and (p.n_bodies, p.gravity) == (5, False)
