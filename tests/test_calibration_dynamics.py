"""Calibration: the MuJoCo module's dynamics (follower loads, creep, dry friction) and what identify holds
fixed or frees."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from stiffflop_mj.calibration import ModuleModel, Recording, fit_registration
from stiffflop_mj.physics.module import ModuleParams, arm_params_from_module, read_module_json, write_module_json


def test_follower_load_turns_with_the_fixture() -> None:
    """A load given in the fixture's frame turns with it: on the straight module it equals the same load
    in the base frame; on a module bent by chamber 1, a compression along the fixture's axis unbends it
    (the moment f (1 - cos theta) / kappa of a tip-tangent load on an arc) and a tension bends it further,
    where the same vectors fixed in the base frame act along the rest axis instead."""
    module = ModuleParams(mass_kg=1e-5, fixture_mass_kg=0.0)
    model = ModuleModel(module)
    t = np.arange(30) * 0.05
    axial = np.tile([0.0, 0.0, -0.3], (30, 1))
    straight = [model.replay(t, np.zeros((30, 3)), axial, loads_frame=f)[0][-1] for f in ("base", "fixture")]
    np.testing.assert_allclose(straight[0], straight[1], atol=1e-9)
    p = np.tile([1.2e5, 0.0, 0.0], (30, 1))

    def tilt(force: np.ndarray | None, frame: str = "fixture") -> float:
        rots = model.replay(t, p, force, loads_frame=frame)[1]
        return float(np.degrees(np.arccos(rots[-1, 2, 2])))

    free = tilt(None)
    assert 20.0 < free < 120.0
    assert tilt(axial) < free - 1.0 < free + 1.0 < tilt(-axial)
    assert abs(tilt(axial) - tilt(axial, "base")) > 1.0
    with pytest.raises(ValueError, match="loads_frame"):
        model.replay(t, p, axial, loads_frame="tracker")


def test_load1_force_pulses_push_along_the_tip_axis(load1: Recording) -> None:
    """The evidence for the follower load (identify.LOAD_SIGN): at the peak of each of Load1's force pulses
    the reading lies along the tip marker's axis, and the tip moves with the reading's lateral part."""
    F = np.linalg.norm(load1.force_n, axis=1)
    on = F > 0.2
    starts = np.flatnonzero(on[1:] & ~on[:-1]) + 1
    ends = np.flatnonzero(~on[1:] & on[:-1]) + 1
    pulses = [(s, e) for s, e in zip(starts, ends, strict=True) if e - s >= 5]
    assert len(pulses) == 4
    R = load1.tip_rotations()
    for s, e in pulses:
        k = s + int(np.argmax(F[s:e]))
        local = R[k].T @ load1.force_n[k]
        assert local[2] / np.linalg.norm(local) > 0.85  # along the marker's z: the tip's axis, to the base
        moved = load1.tip_m[k] - load1.tip_m[s - 25:s - 10].mean(axis=0)
        lateral = load1.force_n[k, :2]
        assert moved[:2] @ lateral / (np.linalg.norm(moved[:2]) * np.linalg.norm(lateral)) > 0.95
        assert np.linalg.norm(moved) > 0.015  # m


def test_creep_builds_up_the_share_of_the_load_it_is_given() -> None:
    """A pressure step on a module with creep_fraction f and creep_time_s tau: the bend right after the
    fast response is (1 - f) of the module's without creep, it then approaches the same steady state as
    1 - f exp(-t / tau) does (small bends: the tip's lateral offset is linear in the load)."""
    plain = ModuleParams(mass_kg=1e-4, fixture_mass_kg=0.0, gravity_dir=(0.0, 0.0, -1.0))
    f, tau = 0.3, 0.5
    creep = replace(plain, creep_fraction=f, creep_time_s=tau)
    assert ModuleModel(plain).model.nu == 3 and ModuleModel(creep).model.nu == 6
    t = np.arange(80) * 0.05
    p = np.zeros((80, 3))
    p[1:, 0] = 0.05e5  # a step of 5 kPa on chamber 1 after the first sample
    lateral = [np.hypot(*ModuleModel(m).replay(t, p)[0][:, :2].T) for m in (plain, creep)]
    rest = lateral[0][0]
    ratio = (lateral[1] - rest) / (lateral[0][-1] - rest)
    expected = 1.0 - f * np.exp(-(t - t[1]) / tau)
    for k in (4, 10, 20, 79):  # 0.15 s after the step (the fast part settled) up to 3.9 s
        assert ratio[k] == pytest.approx(expected[k], abs=0.02)
    with pytest.raises(ValueError, match="creep_fraction"):
        ModuleParams(creep_fraction=1.0)


def test_dry_friction_leaves_a_hysteresis_of_friction_over_stiffness() -> None:
    """A slow pressure ramp up and down on a module with dry friction: at the same pressure the bend on the
    way down exceeds the bend on the way up by the dead band 2 M_f / K_b (each hinge of the chain carries
    the whole moment, so the module's dead band does not depend on N) and the elongation by 2 F_f / K_a;
    without friction the two branches agree, and the module with friction stays bent, by at most M_f / K_b
    (each hinge stuck somewhere in its own band), when the pressure is off again."""
    plain = ModuleParams(mass_kg=1e-3, fixture_mass_kg=0.0, bend_stiffness_nm_per_rad=0.0144)
    m_f, f_f = 3e-4, 0.3  # N m, N
    rough = replace(plain, bend_friction_nm=m_f, axial_friction_n=f_f)
    t = np.arange(260) * 0.05
    ramp = np.concatenate([np.linspace(0.0, 0.5e5, 100), np.linspace(0.5e5, 0.0, 100), np.zeros(60)])

    def branches(module: ModuleParams, p: np.ndarray, n_bodies: int = 5) -> tuple[np.ndarray, np.ndarray]:
        tips, rots = ModuleModel(module, n_bodies=n_bodies).replay(t, p)
        return np.arccos(np.clip(rots[:, 2, 2], -1.0, 1.0)), tips[:, 2]  # bend [rad], tip height [m]

    one = np.column_stack([ramp, 0 * ramp, 0 * ramp])
    smooth, bend = branches(plain, one)[0], branches(rough, one)[0]
    up, down = 50, 150  # both at 25 kPa
    band = 2.0 * m_f / plain.bend_stiffness_nm_per_rad
    assert bend[down] - bend[up] == pytest.approx(band, rel=0.2)
    assert abs(smooth[down] - smooth[up]) < 0.1 * band
    assert 0.1 * band < bend[-1] < 0.55 * band and smooth[-1] < 0.01 * band
    ten = branches(rough, one, n_bodies=10)[0]
    assert ten[down] - ten[up] == pytest.approx(bend[down] - bend[up], rel=0.15)
    three = np.column_stack([ramp] * 3)  # all chambers: elongation only
    z_smooth, z = branches(plain, three)[1], branches(rough, three)[1]
    axial_band = 2.0 * f_f / plain.axial_stiffness_n_per_m
    assert z[down] - z[up] == pytest.approx(axial_band, rel=0.2)
    assert abs(z_smooth[down] - z_smooth[up]) < 0.1 * axial_band


@pytest.mark.parametrize("name", ["bend_friction_nm", "axial_friction_n"])
@pytest.mark.parametrize("value", [-1e-4, float("nan"), float("inf"), True, "0.1"])
def test_dry_friction_refuses_bad_values(name: str, value: object) -> None:
    with pytest.raises(ValueError, match=f"{name} must be a finite number >= 0"):
        ModuleParams(**{name: value})  # type: ignore[arg-type]


def test_dry_friction_round_trips_through_module_json_and_stays_out_of_the_arm(tmp_path: Path) -> None:
    """module.json keeps the friction; a file written before it existed (no friction keys) reads as none;
    the arm built from a module has no friction term (the same ArmParams with and without it)."""
    module = ModuleParams(bend_friction_nm=2.5e-4, axial_friction_n=0.12, uncertainty={"bend_friction_mnm": 0.01})
    path = write_module_json(module, tmp_path / "m.json")
    assert read_module_json(path) == module
    raw = json.loads(path.read_text())
    assert raw["bend_friction_nm"] == 2.5e-4 and raw["axial_friction_n"] == 0.12
    older = tmp_path / "older.json"
    older.write_text(json.dumps({k: v for k, v in raw.items() if "friction" not in k}))
    old = read_module_json(older)
    assert old.bend_friction_nm == 0.0 and old.axial_friction_n == 0.0
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({**raw, "axial_friction_n": -0.1}))
    with pytest.raises(ValueError, match=r"bad\.json: axial_friction_n must be a finite number >= 0"):
        read_module_json(bad)
    assert arm_params_from_module(module) == arm_params_from_module(old)


def test_identify_holds_the_fixed_parameters_and_refuses_unknown_names(noload: Recording) -> None:
    from stiffflop_mj.calibration import identify

    start = ModuleParams(mass_kg=0.0168, creep_fraction=0.05)
    rec = replace(noload, time_s=noload.time_s[:200], pressures_pa=noload.pressures_pa[:200],
                  tip_m=noload.tip_m[:200], tip_quat=None)
    fit = identify([rec], start=start, fixed=("mass_kg", "creep_fraction"), max_evals=3)
    assert fit.module.mass_kg == pytest.approx(0.0168, rel=1e-12)
    assert fit.module.creep_fraction == pytest.approx(0.05, rel=1e-12)
    assert "mass_kg" not in fit.std and "bend_stiffness_nm_per_rad" in fit.std
    assert "bend_friction_mnm" not in fit.std and fit.module.bend_friction_nm == 0.0  # not identified by default
    with pytest.raises(ValueError, match=r"unknown parameters \['mass'\]"):
        identify([rec], start=start, fixed=("mass",), max_evals=1)


def test_friction_from_none_has_a_finite_difference_that_points_to_it(noload: Recording) -> None:
    """identify starts the friction from none (mN m and N, lower bound 0): on the replay of a module with
    dry friction, the finite-difference step of identify at 0 (1e-3 in each) moves the registered tip by
    micrometres and lowers the error, for both values; identify(with_friction=True) frees them."""
    from stiffflop_mj.calibration import identify
    from stiffflop_mj.calibration.identify import FRICTION, PARAMETERS

    truth = ModuleParams(bend_stiffness_nm_per_rad=0.02, bend_friction_nm=3e-4, axial_friction_n=0.1)
    t, p = noload.time_s[:300], noload.pressures_pa[:300]
    measured = ModuleModel(truth).replay(t, p)[0]

    def residual(bend_mnm: float, axial_n: float) -> np.ndarray:
        tips = ModuleModel(replace(truth, bend_friction_nm=bend_mnm * 1e-3, axial_friction_n=axial_n)).replay(t, p)[0]
        return fit_registration(tips, measured).apply(tips) - measured

    r0 = residual(0.0, 0.0)
    for step in ((1e-3, 0.0), (0.0, 1e-3)):
        r = residual(*step)
        assert 1e-7 < np.abs(r - r0).max() < 1e-4  # m
        assert (r**2).sum() < (r0**2).sum()
    rec = replace(noload, time_s=t, pressures_pa=p, tip_m=measured, tip_quat=None)
    others = [name for name, _ in PARAMETERS if name not in FRICTION and name != "bend_stiffness_nm_per_rad"]
    fit = identify([rec], start=replace(truth, bend_friction_nm=0.0, axial_friction_n=0.0), with_friction=True,
                   fixed=others, max_evals=1)
    assert set(fit.std) == {*FRICTION, "bend_stiffness_nm_per_rad"}
