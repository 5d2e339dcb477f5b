"""Calibration against the real module: readers, registration, the MuJoCo module against analytic
oracles, the baseline, module.json, arm scaling, and the calibrate/validate commands."""

from __future__ import annotations

import importlib
import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import scipy.io
from scipy.spatial.transform import Rotation

from stiffflop_mj import data_path
from stiffflop_mj.calibration import (
    ModuleModel,
    Recording,
    baseline_tips,
    fit_baseline,
    fit_registration,
    read_recording,
    registered_baseline,
    tip_errors,
    write_csv,
)
from stiffflop_mj.calibration.baseline import check_baseline
from stiffflop_mj.calibration.recordings import align_inputs, input_delay_samples
from stiffflop_mj.cli.main import main
from stiffflop_mj.physics.arm_model import ArmParams
from stiffflop_mj.physics.module import ModuleParams, arm_params_from_module, read_module_json, write_module_json

DATA = data_path("stiff-flop-module")
identify_module = importlib.import_module("stiffflop_mj.calibration.identify")  # the module, not the function


def _module_json(tmp_path: Path, recording: Recording) -> Path:
    """A module.json with a baseline fitted to the recording (parameters: the defaults)."""
    module = ModuleParams()
    base = fit_baseline([recording], length_m=module.length_m, fixture_length_m=module.fixture_length_m)
    return write_module_json(replace(module, baseline=base), tmp_path / "module.json")


# ---- recordings ---------------------------------------------------------------------------------------
def test_shipped_recordings_read_in_both_layouts(noload: Recording, load1: Recording) -> None:
    assert (DATA / "LICENCE").is_file() and "S.M.Hadi Sadati" in (DATA / "LICENCE").read_text()
    assert noload.samples == 1094 and load1.samples == 1109
    for rec in (noload, load1):
        np.testing.assert_allclose(np.diff(rec.time_s), 0.05, atol=1e-6)
        np.testing.assert_array_equal(rec.pressures_pa[0], 0.0)  # gauge: minus the first sample
        assert 1.0e5 < rec.pressures_pa.max() < 1.2e5  # about 1.1 bar gauge at most
        assert rec.tip_quat is not None and rec.tip_quat.shape == (rec.samples, 4)
    assert not noload.has_force and load1.has_force and load1.moment_nm is not None
    np.testing.assert_array_equal(load1.force_n[0], 0.0)
    assert 0.3 < np.abs(load1.force_n).max() < 2.0  # N
    # the tip point: tip marker minus base marker
    raw = scipy.io.loadmat(str(DATA / "NoLoad.mat"))["NoLoad"]
    np.testing.assert_allclose(noload.tip_m, (raw[:, 11:14] - raw[:, 4:7]) * 1e-3, atol=1e-12)


def test_tip_marker_sits_on_the_module_axis_at_rest(noload: Recording, load1: Recording) -> None:
    """Why the reader keeps the marker itself (recordings docstring): at rest it lies on the axis through
    the base marker, and its local x, along which TMTDyn removes 14.5 mm, is perpendicular to that axis,
    turned differently about it in the two recordings."""
    x_axes = []
    for rec in (noload, load1):
        tip = rec.tip_m[0] * 1e3
        assert np.hypot(tip[0], tip[1]) < 2.0 and 60.0 < tip[2] < 70.0  # mm: on the axis, l_s + l_f beyond
        x_axis = Rotation.from_quat(rec.tip_quat[0, [1, 2, 3, 0]]).apply([1.0, 0.0, 0.0])
        assert abs(x_axis[2]) < 0.03
        x_axes.append(x_axis)
    assert np.degrees(np.arccos(np.clip(x_axes[0] @ x_axes[1], -1.0, 1.0))) > 30.0


def test_input_delay_is_found_and_removed(noload: Recording, load1: Recording) -> None:
    assert input_delay_samples(noload) == 0
    assert input_delay_samples(load1) == 3
    aligned, k = align_inputs(load1)
    assert k == 3 and input_delay_samples(aligned) == 0
    np.testing.assert_array_equal(aligned.pressures_pa[3:], load1.pressures_pa[:-3])
    np.testing.assert_array_equal(aligned.tip_m, load1.tip_m)
    # a synthetic delay of 5 samples is recovered
    late = replace(noload, tip_m=np.concatenate([np.repeat(noload.tip_m[:1], 5, axis=0), noload.tip_m[:-5]]))
    assert input_delay_samples(late) == 5


def test_csv_round_trip(tmp_path: Path, load1: Recording) -> None:
    path = write_csv(load1, tmp_path / "load1.csv")
    header = [line for line in path.read_text().splitlines() if not line.startswith("#")][0]
    assert header.startswith("time_s,p1_pa,p2_pa,p3_pa,tip_x_m,tip_y_m,tip_z_m") and "fx_n" in header
    again = read_recording(path)
    for a, b in ((again.time_s, load1.time_s), (again.pressures_pa, load1.pressures_pa),
                 (again.tip_m, load1.tip_m), (again.force_n, load1.force_n), (again.moment_nm, load1.moment_nm)):
        np.testing.assert_allclose(a, b, rtol=1e-8, atol=1e-12)


@pytest.mark.parametrize("content, problem", [
    ("time_s,p1_pa,p2_pa,tip_x_m,tip_y_m,tip_z_m\n0,0,0,0,0,0\n", "lacks columns ['p3_pa']"),
    ("time_s,p1_pa,p2_pa,p3_pa,tip_x_m,tip_y_m,tip_z_m,speed\n", "unknown columns ['speed']"),
    ("time_s,p1_pa,p2_pa,p3_pa,tip_x_m,tip_y_m,tip_z_m\n0,0,0,0,0,0,0\n0.05,1,1,x,0,0,0\n", "line 3"),
    ("time_s,p1_pa,p2_pa,p3_pa,tip_x_m,tip_y_m,tip_z_m\n0,0,0,0,0,0,0\n0.05,1,1,1,0,0\n", "line 3 has 6 fields"),
    ("time_s,p1_pa,p2_pa,p3_pa,tip_x_m,tip_y_m,tip_z_m,fx_n\n0,0,0,0,0,0,0,0\n1,1,1,1,0,0,0,0\n", "all of"),
    ("time_s,p1_pa,p2_pa,p3_pa,tip_x_m,tip_y_m,tip_z_m\n0,0,0,0,0,0,0\n0,1,1,1,0,0,0\n", "strictly increasing"),
    ("time_s,p1_pa,p2_pa,p3_pa,tip_x_m,tip_y_m,tip_z_m\n0,0,0,0,0,0,0\n1,0,0,0,0,0,0\n", "never pressurized"),
])
def test_malformed_csv_is_refused_naming_the_file(tmp_path: Path, content: str, problem: str) -> None:
    path = tmp_path / "bad.csv"
    path.write_text(content)
    with pytest.raises(ValueError) as err:
        read_recording(path)
    assert str(path) in str(err.value) and problem in str(err.value)


def test_recordings_in_the_wrong_units_are_refused_with_the_hint(tmp_path: Path, noload: Recording) -> None:
    short = replace(noload, time_s=noload.time_s[:12], pressures_pa=noload.pressures_pa[:12],
                    tip_m=noload.tip_m[:12], tip_quat=noload.tip_quat[:12])
    cases = {"ms": (replace(noload, time_s=noload.time_s * 1e3), "milliseconds"),
             "mm": (replace(noload, tip_m=noload.tip_m * 1e3), "millimetres"),
             "bar": (replace(noload, pressures_pa=noload.pressures_pa / 1e5), "bar"),
             "outlier": (replace(noload, pressures_pa=np.where(np.arange(noload.samples)[:, None] == 500, 1e12,
                                                               noload.pressures_pa)), "outliers"),
             "short": (short, "at least 20")}
    for name, (rec, hint) in cases.items():
        path = write_csv(rec, tmp_path / f"{name}.csv")
        with pytest.raises(ValueError) as err:
            read_recording(path)
        assert str(path) in str(err.value) and hint in str(err.value), name
    good = write_csv(noload, tmp_path / "good.csv")
    text = good.read_text(encoding="utf-8")
    bom = tmp_path / "bom.csv"
    bom.write_text("\ufeff" + "\n".join(line for line in text.splitlines() if not line.startswith("#")),
                   encoding="utf-8")
    np.testing.assert_array_equal(read_recording(bom).tip_m, read_recording(good).tip_m)
    lines = [line for line in text.splitlines() if not line.startswith("#")]
    twice = tmp_path / "twice.csv"
    twice.write_text("\n".join([lines[0] + ",p1_pa"] + [row + "," + row.split(",")[1] for row in lines[1:]]))
    with pytest.raises(ValueError, match=r"columns \['p1_pa'\] appear more than once"):
        read_recording(twice)


def test_malformed_mat_and_paths_are_refused(tmp_path: Path) -> None:
    wrong = tmp_path / "wrong.mat"
    scipy.io.savemat(str(wrong), {"Wrong": np.zeros((10, 5))})
    garbage = tmp_path / "garbage.mat"
    garbage.write_bytes(b"not a mat file at all")
    two = tmp_path / "two.mat"
    scipy.io.savemat(str(two), {"A": np.zeros((3, 18)), "B": np.zeros((3, 18))})
    cases = {wrong: "18 (NoLoad) or 30 (Load1) columns", garbage: "not a readable MATLAB", two: "one matrix",
             tmp_path / "missing.mat": "no such file", tmp_path: "is a folder", tmp_path / "x.txt": "format"}
    (tmp_path / "x.txt").write_text("1 2 3")
    for path, problem in cases.items():
        with pytest.raises(ValueError) as err:
            read_recording(path)
        assert str(path) in str(err.value) and problem in str(err.value), str(err.value)


def test_tracker_dropouts_are_left_out_and_missing_inputs_refused(tmp_path: Path, noload: Recording,
                                                                   load1: Recording) -> None:
    """Rows where the tracker lost the tip (NaN marker, zero quaternion, empty CSV field) are left out and
    counted; the other rows read exactly as without the dropouts; a missing input is refused, naming its row."""
    raw = scipy.io.loadmat(str(DATA / "Load1.mat"))["Load1"]
    lost = raw.copy()
    lost[[100, 101], 17] = np.nan  # tip marker
    lost[300, 11] = np.inf  # base marker
    lost[700, 20:24] = 0.0  # quaternion
    scipy.io.savemat(str(tmp_path / "lost.mat"), {"Load1": lost})
    rec = read_recording(tmp_path / "lost.mat")
    keep = np.setdiff1d(np.arange(load1.samples), [100, 101, 300, 700])
    assert rec.untracked_samples == 4 and rec.samples == load1.samples - 4
    for a, b in ((rec.time_s, load1.time_s), (rec.pressures_pa, load1.pressures_pa), (rec.tip_m, load1.tip_m),
                 (rec.tip_quat, load1.tip_quat), (rec.force_n, load1.force_n), (rec.moment_nm, load1.moment_nm)):
        np.testing.assert_array_equal(a, b[keep])
    bad = raw.copy()
    bad[200, 8] = np.nan  # a pressure
    scipy.io.savemat(str(tmp_path / "bad.mat"), {"Load1": bad})
    with pytest.raises(ValueError, match=r"bad.mat: row 201: the pressure is missing"):
        read_recording(tmp_path / "bad.mat")
    blind = raw.copy()
    blind[15:, 17] = np.nan
    scipy.io.savemat(str(tmp_path / "blind.mat"), {"Load1": blind})
    with pytest.raises(ValueError, match=r"the tracker saw the tip in 15 of 1109 rows"):
        read_recording(tmp_path / "blind.mat")
    lines = write_csv(noload, tmp_path / "n.csv").read_text().splitlines()
    head = [i for i, line in enumerate(lines) if not line.startswith("#")][0]
    for row, column in ((50, 4), (60, 7)):  # tip_x_m empty, tip_qw nan
        fields = lines[head + row].split(",")
        fields[column] = "" if column == 4 else "nan"
        lines[head + row] = ",".join(fields)
    (tmp_path / "gaps.csv").write_text("\n".join(lines) + "\n")
    gaps = read_recording(tmp_path / "gaps.csv")
    assert gaps.untracked_samples == 2 and gaps.samples == noload.samples - 2
    np.testing.assert_allclose(gaps.tip_m, np.delete(noload.tip_m, [49, 59], axis=0), rtol=1e-8, atol=1e-12)
    fields = lines[head + 80].split(",")
    fields[2] = ""
    lines[head + 80] = ",".join(fields)
    (tmp_path / "nop.csv").write_text("\n".join(lines) + "\n")
    with pytest.raises(ValueError, match=r"nop.csv: line 81: the pressure is missing"):
        read_recording(tmp_path / "nop.csv")


# ---- registration -----------------------------------------------------------------------------------
def test_registration_recovers_a_rigid_transform() -> None:
    rng = np.random.default_rng(3)
    x = rng.normal(size=(50, 3))
    R = Rotation.from_rotvec([0.3, -1.2, 2.0]).as_matrix()
    t = np.array([0.1, -0.2, 0.3])
    y = x @ R.T + t
    reg = fit_registration(x, y)
    np.testing.assert_allclose(reg.rotation, R, atol=1e-10)
    np.testing.assert_allclose(reg.translation_m, t, atol=1e-10)
    errors, _ = tip_errors(x, y + 1e-3 * rng.normal(size=y.shape))
    assert errors.mean() < 2e-3
    with pytest.raises(ValueError, match="registration"):
        fit_registration(x[:2], y[:2])


# ---- the MuJoCo module against analytic oracles ------------------------------------------------------
def _cc_tip(module: ModuleParams, bend: np.ndarray, elongation_m: float) -> np.ndarray:
    """Constant-curvature oracle: end of an arc of bend vector (Theta_x, Theta_y) plus the fixture."""
    beta = float(np.hypot(*bend))
    d = np.array([bend[1], -bend[0]]) / beta  # bending direction in the base x-y plane
    L = module.length_m + elongation_m
    lf = module.tip_point_m[2]
    lateral = L * (1 - math.cos(beta)) / beta + lf * math.sin(beta)
    return np.array([lateral * d[0], lateral * d[1], L * math.sin(beta) / beta + lf * math.cos(beta)])


@pytest.mark.parametrize("chamber", [0, 1, 2])
def test_module_statics_match_constant_curvature(chamber: int) -> None:
    module = ModuleParams(gravity_dir=(0.0, 0.0, -1.0), mass_kg=1e-4, fixture_mass_kg=0.0,
                          pressure_quadratic_per_pa=2e-6)
    model = ModuleModel(module, n_bodies=8, timestep_s=0.002)
    p = np.zeros((40, 3))
    p[:, chamber] = 0.3e5
    tips, _ = model.replay(np.arange(40) * 0.05, p)
    force = module.chamber_area_m2[chamber] * float(module.effective_pressure(np.array(0.3e5)))
    psi = module.chamber_angles_rad[chamber]
    r = module.chamber_radius_m[chamber]
    bend = force * r * np.array([math.sin(psi), -math.cos(psi)]) / module.bend_stiffness_nm_per_rad
    expected = _cc_tip(module, bend, force / module.axial_stiffness_n_per_m)
    # a uniform bending moment bends the chain into an arc; gravity on 0.1 g is negligible
    np.testing.assert_allclose(tips[-1], expected, atol=2e-4 * module.total_length_m * 10)


def test_module_tip_force_matches_the_discrete_cantilever() -> None:
    module = ModuleParams(mass_kg=1e-5, fixture_mass_kg=0.0)
    N = 6
    model = ModuleModel(module, n_bodies=N, timestep_s=0.002)
    F = np.tile([0.02, 0.0, 0.0], (40, 1))  # small lateral force [N]
    tips, _ = model.replay(np.arange(40) * 0.05, np.zeros((40, 3)), F)
    # hinges sit at the disks, (k - 1/2) L / N; each turns by M / k_h with M = F (z_tip - z_k)
    ds = module.length_m / N
    z_tip = module.length_m + module.tip_point_m[2]
    zk = (np.arange(1, N + 1) - 0.5) * ds
    k_h = module.bend_stiffness_nm_per_rad * N
    deflection = float(np.sum(0.02 * (z_tip - zk) ** 2 / k_h))
    assert tips[-1, 0] == pytest.approx(deflection, rel=0.03)
    assert abs(tips[-1, 1]) < 1e-3 * deflection


# ---- baseline, module.json, arm scaling ---------------------------------------------------------------
def test_baseline_recovers_its_own_gains(noload: Recording) -> None:
    rng = np.random.default_rng(0)
    psi = np.array([0.0, 2.0, 4.0]) * np.pi / 3.0
    G = np.stack([np.sin(psi), -np.cos(psi), 0.02 * np.ones(3)]) * 0.8e-5 + 1e-7 * rng.normal(size=(3, 3))
    truth = {"length_m": 0.044, "fixture_length_m": 0.0145, "gain_per_pa": G, "compliance_m_per_n": 0.0}
    tips = baseline_tips(truth, noload.pressures_pa, None)
    R = Rotation.from_rotvec([0.2, 0.1, -0.4]).as_matrix()
    synthetic = replace(noload, tip_m=tips @ R.T + np.array([0.01, 0.02, -0.03]))
    fitted = fit_baseline([synthetic], length_m=0.044, fixture_length_m=0.0145)
    t, reg = registered_baseline(fitted, synthetic)
    assert np.linalg.norm(reg.apply(t) - synthetic.tip_m, axis=1).max() < 1e-6


def test_module_json_round_trip_and_refusals(tmp_path: Path) -> None:
    module = ModuleParams(bend_stiffness_nm_per_rad=0.07, uncertainty={"mass_kg": 0.002}, baseline={"a": 1})
    path = write_module_json(module, tmp_path / "m.json")
    assert read_module_json(path) == module
    bad = {"not json": "{", "wrong schema": json.dumps({"schema": "other"}),
           "unknown key": json.dumps({**module.to_json(), "colour": "red"}),
           "bad value": json.dumps({**module.to_json(), "mass_kg": -1.0}),
           "bad vector": json.dumps({**module.to_json(), "gravity_dir": [0, 0, 2]}),
           "missing key": json.dumps({k: v for k, v in module.to_json().items() if k != "chamber_area_m2"})}
    for name, text in bad.items():
        p = tmp_path / f"{name.replace(' ', '_')}.json"
        p.write_text(text)
        with pytest.raises(ValueError) as err:
            read_module_json(p)
        assert str(p) in str(err.value) and "\n" not in str(err.value), name
    with pytest.raises(ValueError, match="no such file"):
        read_module_json(tmp_path / "none.json")
    p = tmp_path / "missing key.json"
    p.write_text(json.dumps({k: v for k, v in module.to_json().items() if k != "chamber_area_m2"}))
    with pytest.raises(ValueError, match=r"missing keys \['chamber_area_m2'\]"):
        read_module_json(p)


def test_a_malformed_baseline_is_refused_naming_the_problem() -> None:
    good = {"length_m": 0.044, "fixture_length_m": 0.0145, "gain_per_pa": np.eye(3).tolist(),
            "compliance_m_per_n": 0.0}
    check_baseline(good)
    bad = {"not an object": "none", "missing gain": {k: v for k, v in good.items() if k != "gain_per_pa"},
           "2x2 gain": {**good, "gain_per_pa": [[1, 0], [0, 1]]},
           "NaN gain": {**good, "gain_per_pa": [[float("nan")] * 3] * 3},
           "negative length": {**good, "length_m": -1.0}, "text compliance": {**good, "compliance_m_per_n": "x"}}
    for name, params in bad.items():
        with pytest.raises(ValueError, match="baseline") as err:
            check_baseline(params)
        assert "\n" not in str(err.value), name


def test_arm_from_a_module_follows_the_scaling_rule() -> None:
    module = ModuleParams(bend_stiffness_nm_per_rad=0.06, axial_stiffness_n_per_m=150.0,
                          chamber_area_m2=(2e-5, 3e-5, 2.5e-5), pressure_quadratic_per_pa=1e-6, p_max_pa=1.1e5)
    arm = arm_params_from_module(module, n_segments=3, rest_length_m=0.05, n_bodies=5)
    scale = module.length_m / 0.05
    assert arm.bend_stiffness_nm_per_rad == pytest.approx(0.06 * scale)
    assert arm.axial_stiffness_n_per_m == pytest.approx(150.0 * scale)
    area = 2.5e-5 * (1 + 1e-6 * 1.1e5)
    assert arm.chamber_area_m2 == pytest.approx(area) and arm.p_max_pa == 1.1e5
    assert arm.mass_per_segment_kg == pytest.approx(module.mass_kg / scale)
    assert arm.n_segments == 3 and arm.n_bodies == 5
    own = arm_params_from_module(module)
    assert own.rest_length_m == module.length_m
    assert ArmParams() == ArmParams(rest_length_m=0.05, p_max_pa=2.0e5)  # the defaults stay as they are
    with pytest.raises(ValueError, match="pi"):
        arm_params_from_module(replace(module, bend_stiffness_nm_per_rad=1e-4))


# ---- the commands -----------------------------------------------------------------------------------
def test_validate_fits_only_the_registration(tmp_path: Path, noload: Recording,
                                             monkeypatch: pytest.MonkeyPatch,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    params = _module_json(tmp_path, noload)
    before = params.read_bytes()
    module = read_module_json(params)
    used: list[ModuleParams] = []
    original = identify_module.ModuleModel

    class Spy(original):  # type: ignore[misc, valid-type]
        def __init__(self, m: ModuleParams, **kw: object) -> None:
            used.append(m)
            super().__init__(m, **kw)

    monkeypatch.setattr(identify_module, "ModuleModel", Spy)
    out = tmp_path / "report.json"
    plot = tmp_path / "tips.png"
    assert main(["validate", "--data", str(DATA / "NoLoad.mat"), "--params", str(params), "--json", str(out),
                 "--plot", str(plot)]) == 0
    assert used and all(m == module for m in used)  # every replay ran the module as read
    assert params.read_bytes() == before
    report = json.loads(out.read_text())
    assert {"tip_error_mm", "tip_error_pct", "baseline_tip_error_pct", "samples"} <= set(report)
    assert report["samples"] == 1094 and set(report["tip_error_mm"]) == {"mean", "max"}
    assert report["loads_applied"] is False and report["loads_frame"] is None
    # the error is the replay of that module under the fitted rigid registration
    tips = original(module).replay(noload.time_s, noload.pressures_pa)[0]
    R = np.array(report["registration"]["rotation"])
    err = np.linalg.norm(tips @ R.T + np.array(report["registration"]["translation_m"]) - noload.tip_m, axis=1)
    assert report["tip_error_mm"]["mean"] == pytest.approx(err.mean() * 1e3, rel=1e-4)
    assert report["tip_error_pct"]["mean"] == pytest.approx(err.mean() / 0.0585 * 100, rel=1e-4)
    assert report["wall_time_s"] < 60.0
    assert plot.stat().st_size > 10_000
    assert "baseline mean" in capsys.readouterr().out


def test_validate_scores_the_tracked_samples_of_a_recording_with_dropouts(tmp_path: Path, noload: Recording,
                                                                         capsys: pytest.CaptureFixture[str]) -> None:
    params = _module_json(tmp_path, noload)
    lines = write_csv(noload, tmp_path / "n.csv").read_text().splitlines()
    head = [i for i, line in enumerate(lines) if not line.startswith("#")][0]
    for row in range(300, 320):  # a second of lost tracking during the motion
        fields = lines[head + row].split(",")
        fields[4:7] = ["", "", ""]
        lines[head + row] = ",".join(fields)
    (tmp_path / "gaps.csv").write_text("\n".join(lines) + "\n")
    reports = []
    for name, path in (("full", tmp_path / "n.csv"), ("gaps", tmp_path / "gaps.csv")):
        assert main(["validate", "--data", str(path), "--params", str(params), "--json", str(tmp_path / name)]) == 0
        reports.append(json.loads((tmp_path / name).read_text()))
    full, gaps = reports
    assert (full["samples"], full["untracked_samples"]) == (1094, 0)
    assert (gaps["samples"], gaps["untracked_samples"]) == (1074, 20)
    assert "20 more without a tracked tip left out" in capsys.readouterr().out
    # the replay holds the inputs over the gap: the other samples score as before
    assert gaps["tip_error_mm"]["mean"] == pytest.approx(full["tip_error_mm"]["mean"], rel=0.05)


def test_commands_refuse_bad_inputs_in_one_line(tmp_path: Path, noload: Recording,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    params = _module_json(tmp_path, noload)
    bad_json = tmp_path / "bad.json"
    bad_json.write_text("{}")
    no_baseline = write_module_json(ModuleParams(), tmp_path / "no_baseline.json")
    bad_csv = tmp_path / "bad.csv"
    bad_csv.write_text("time_s,p1_pa\n0,0\n")
    cases = [(["validate", "--data", str(bad_csv), "--params", str(params)], str(bad_csv)),
             (["validate", "--data", str(DATA / "NoLoad.mat"), "--params", str(bad_json)], str(bad_json)),
             (["validate", "--data", str(DATA / "NoLoad.mat"), "--params", str(params), "--json", str(tmp_path)],
              "--json"),
             (["validate", "--data", str(DATA / "NoLoad.mat"), "--params", str(no_baseline)], "no baseline"),
             (["calibrate", "--data", str(bad_csv), "--out", str(tmp_path / "m.json")], str(bad_csv)),
             (["calibrate", "--data", str(DATA / "NoLoad.mat"), "--out", str(tmp_path)], "--out")]
    for argv, named in cases:
        assert main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and named in err, err
    assert not (tmp_path / "m.json").exists()



@pytest.mark.slow
def test_identify_recovers_a_known_module_from_its_own_replay(noload: Recording) -> None:
    """Oracle: data simulated by a known module (with creep) under a known registration; the identified
    module's tip error on them is far below the start's (without creep), and the identifiable ratios and
    the creep come back."""
    from stiffflop_mj.calibration import identify

    truth = ModuleParams(bend_stiffness_nm_per_rad=0.04, axial_stiffness_n_per_m=300.0,
                         chamber_area_m2=(3.0e-5, 3.5e-5, 2.8e-5), chamber_angles_rad=(0.0, 4.2, 2.1),
                         pressure_quadratic_per_pa=3e-6, tip_point_m=(0.0, -0.02, 0.01), creep_fraction=0.15,
                         creep_time_s=1.0)
    rec = replace(noload, time_s=noload.time_s[:500], pressures_pa=noload.pressures_pa[:500],
                  tip_m=noload.tip_m[:500], tip_quat=None)
    tips = ModuleModel(truth).replay(rec.time_s, rec.pressures_pa)[0]
    R = Rotation.from_rotvec([0.4, -0.3, 1.0]).as_matrix()
    rec = replace(rec, tip_m=tips @ R.T + np.array([0.01, 0.0, -0.02]))
    start = replace(truth, chamber_area_m2=(2.5e-5, 4.0e-5, 2.5e-5), pressure_quadratic_per_pa=0.0,
                    tip_point_m=(0.0, 0.0, 0.0145), chamber_angles_rad=(0.0, 4.0, 2.3), creep_fraction=0.0,
                    creep_time_s=2.0)
    fit = identify([rec], start=start, max_evals=20)
    start_err = tip_errors(ModuleModel(start).replay(rec.time_s, rec.pressures_pa)[0], rec.tip_m)[0].mean()
    assert fit.errors_m[0].mean() < 0.1 * start_err and fit.errors_m[0].mean() < 2e-4
    m = fit.module
    for j in range(3):  # bend per pascal, A_j r_j / K_b, is identified even where A, r, K_b are not
        ratio = m.chamber_area_m2[j] * m.chamber_radius_m[j] / m.bend_stiffness_nm_per_rad
        true = truth.chamber_area_m2[j] * truth.chamber_radius_m[j] / truth.bend_stiffness_nm_per_rad
        assert ratio == pytest.approx(true, rel=0.05)
    np.testing.assert_allclose(m.chamber_angles_rad[1:], truth.chamber_angles_rad[1:], atol=0.02)
    assert m.creep_fraction == pytest.approx(truth.creep_fraction, abs=0.02)  # started from none
    assert m.creep_time_s == pytest.approx(truth.creep_time_s, rel=0.1)  # started from 2 s


@pytest.mark.slow
def test_calibrated_noload_meets_the_fitted_target_and_beats_the_baseline(tmp_path: Path) -> None:
    """stiffflop calibrate on NoLoad, then validate on it: mean tip error <= 3 % of l_s + l_f, below the
    baseline's of the same run (about 4 minutes)."""
    out = tmp_path / "noload.json"
    assert main(["calibrate", "--data", str(DATA / "NoLoad.mat"), "--out", str(out)]) == 0
    report_path = tmp_path / "v.json"
    assert main(["validate", "--data", str(DATA / "NoLoad.mat"), "--params", str(out), "--json",
                 str(report_path)]) == 0
    report = json.loads(report_path.read_text())
    assert report["tip_error_pct"]["mean"] <= 3.0
    assert report["tip_error_pct"]["mean"] < report["baseline_tip_error_pct"]["mean"]
    module = read_module_json(out)
    assert module.uncertainty and module.baseline and module.fit["recordings"][0]["samples"] == 1094


def test_geometric_start_matches_the_cross_section_integrated_on_a_grid() -> None:
    """Oracle: the section's second moment and area summed over a fine grid of the annulus less its
    three chamber bores (data README geometry), bent about an axis at 30 degrees to chamber 1."""
    from stiffflop_mj.calibration.identify import (
        CHAMBER_BORE_RADIUS_M,
        INNER_RADIUS_M,
        YOUNG_MODULUS_PA,
        module_from_geometry,
    )

    base = ModuleParams()
    start = module_from_geometry(base, clockwise=True)
    h = 2e-5
    x, y = np.meshgrid(np.arange(-0.0125, 0.0125, h) + h / 2, np.arange(-0.0125, 0.0125, h) + h / 2)
    rho = np.hypot(x, y)
    inside = (rho <= base.outer_radius_m) & (rho >= INNER_RADIUS_M)
    for psi, arm in zip((0.0, 2.0 * np.pi / 3, 4.0 * np.pi / 3), base.chamber_radius_m, strict=True):
        inside &= np.hypot(x - arm * np.cos(psi), y - arm * np.sin(psi)) > CHAMBER_BORE_RADIUS_M
    axis = np.radians(30.0)
    lever = -x * np.sin(axis) + y * np.cos(axis)
    inertia, area = (lever[inside] ** 2).sum() * h * h, inside.sum() * h * h
    L = base.length_m
    assert start.bend_stiffness_nm_per_rad == pytest.approx(YOUNG_MODULUS_PA * inertia / L, rel=0.01)
    assert start.axial_stiffness_n_per_m == pytest.approx(YOUNG_MODULUS_PA * area / L, rel=0.01)
    np.testing.assert_allclose(start.chamber_area_m2, np.pi * CHAMBER_BORE_RADIUS_M**2)
    np.testing.assert_allclose(start.chamber_angles_rad, np.radians([0.0, 240.0, 120.0]))
    other = module_from_geometry(base, clockwise=False)
    np.testing.assert_allclose(other.chamber_angles_rad, np.radians([0.0, 120.0, 240.0]))
    assert start.tip_point_m == (0.0, 0.0, base.fixture_length_m)


def test_calibration_functions_refuse_bad_arguments(tmp_path: Path, noload: Recording) -> None:
    from stiffflop_mj.calibration import error_stats, identify

    with pytest.raises(ValueError, match="recordings: expected a non-empty sequence"):
        identify([])
    with pytest.raises(ValueError, match="recordings: expected a non-empty sequence"):
        identify(noload)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="errors_m: expected a non-empty"):
        error_stats(np.zeros(0), 0.0585)
    with pytest.raises(ValueError, match="length_m"):
        error_stats(np.ones(3), 0.0)
    with pytest.raises(ValueError, match="registration: the point sets contain NaN"):
        fit_registration(np.full((5, 3), np.nan), np.zeros((5, 3)))
    plain = write_csv(noload, tmp_path / "r.csv")
    text = plain.read_text()
    blank = tmp_path / "blank.csv"
    blank.write_text(text + "\n\n")  # trailing blank lines, as editors leave them
    np.testing.assert_array_equal(read_recording(blank).tip_m, read_recording(plain).tip_m)
    lines = text.splitlines()
    row = next(i for i, line in enumerate(lines) if line[0].isdigit())
    cells = lines[row].split(",")
    cells[2] = "abc"
    lines[row] = ",".join(cells)
    bad = tmp_path / "cell.csv"
    bad.write_text("\n".join(lines))
    with pytest.raises(ValueError, match=r"column p2_pa: 'abc' is not a number"):
        read_recording(bad)
