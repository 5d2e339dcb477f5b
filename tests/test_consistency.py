"""The consistency command: physics versus the analytic model, report format, CLI behaviour."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from stiffflop_mj.cli.main import main
from stiffflop_mj.physics.arm_model import ArmParams
from stiffflop_mj.physics.consistency import evaluate, random_configurations
from stiffflop_mj.physics.control import ShapeController
from stiffflop_mj.physics.sim import Simulation

KEYS = {"n_links", "rest_length_m", "arm_length_m", "gravity", "configs", "open_loop_tip_error_pct",
        "closed_loop_tip_error_pct", "backbone_deviation_pct", "per_config"}


@pytest.mark.parametrize("n_segments", [1, 2, 3])
def test_random_configurations_are_feasible_and_reachable(n_segments: int) -> None:
    p = ArmParams(n_segments=n_segments, n_bodies=5, gravity=True)
    ctrl = ShapeController(Simulation(params=p))
    q = random_configurations(p, 20, np.random.default_rng(0), controller=ctrl)
    assert q.shape == (20, 3 * n_segments)
    assert np.all(p.arm.feasible(q))
    assert all(ctrl.reachable(row) for row in q)
    again = random_configurations(p, 20, np.random.default_rng(0), controller=ctrl)
    np.testing.assert_array_equal(q, again)


@pytest.mark.parametrize("gravity", [False, True])
def test_evaluate_meets_the_targets_on_a_few_configs(gravity: bool) -> None:
    p = ArmParams(n_segments=3, n_bodies=10, gravity=gravity)
    ctrl = ShapeController(Simulation(params=p)) if gravity else None
    q = random_configurations(p, 3, np.random.default_rng(42), controller=ctrl)
    report = evaluate(q, params=p)
    assert KEYS <= set(report)
    assert report["configs"] == 3 and report["n_links"] == 3 and report["gravity"] is gravity
    assert report["arm_length_m"] == pytest.approx(0.15)
    closed = report["closed_loop_tip_error_pct"]
    assert closed["max"] <= (0.5 if gravity else 0.2)
    if not gravity:
        assert report["open_loop_tip_error_pct"]["max"] <= 4.0
        assert report["backbone_deviation_pct"]["max"] <= 2.0
    row = report["per_config"][0]
    np.testing.assert_allclose(row["q_over_L0"], q[0] / p.rest_length_m, atol=1e-6)
    assert row["closed_loop_converged"]


def test_cli_writes_json_from_a_configs_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    configs = np.array([[0.0, 0.0, 1.3], [0.3, 0.1, 1.2]])  # units of L0, K = 1
    path = tmp_path / "configs.npy"
    np.save(path, configs)
    out = tmp_path / "report.json"
    assert main(["consistency", "--configs", str(path), "--bodies", "5", "--json", str(out)]) == 0
    report = json.loads(out.read_text())
    assert KEYS <= set(report)
    assert report["n_links"] == 1 and report["configs"] == 2 and report["gravity"] is False
    assert report["closed_loop_tip_error_pct"]["max"] <= 0.2
    printed = capsys.readouterr().out
    assert "summary over 2 configs" in printed


def test_cli_random_configs(tmp_path: Path) -> None:
    out = tmp_path / "r.json"
    args = ["consistency", "--n", "2", "--seed", "3", "--segments", "2", "--bodies", "5", "--gravity", "on",
            "--json", str(out)]
    assert main(args) == 0
    report = json.loads(out.read_text())
    assert report["gravity"] is True and report["seed"] == 3 and len(report["per_config"]) == 2


def test_cli_rejects_bad_configs(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad_shape = tmp_path / "bad.npy"
    np.save(bad_shape, np.ones((3, 4)))
    assert main(["consistency", "--configs", str(bad_shape)]) == 2
    assert "(M, 3K)" in capsys.readouterr().err
    infeasible = tmp_path / "infeasible.npy"
    np.save(infeasible, np.array([[0.0, 0.0, 3.0]]))  # 200 % elongation
    assert main(["consistency", "--configs", str(infeasible)]) == 2
    assert "feasible" in capsys.readouterr().err
    assert main(["consistency", "--configs", str(tmp_path / "missing.npy")]) == 2
    assert "no such file" in capsys.readouterr().err
    garbage = tmp_path / "garbage.npy"
    garbage.write_bytes(b"\x93NUMPY truncated")
    assert main(["consistency", "--configs", str(garbage)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and str(garbage) in err


def test_cli_refuses_a_folder_as_json_output_before_any_work(tmp_path: Path,
                                                             capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["consistency", "--n", "1", "--json", str(tmp_path)]) == 2
    err = capsys.readouterr()
    assert "--json" in err.err and "folder" in err.err
    assert "consistency: K=" not in err.out  # refused before the simulation started


@pytest.mark.slow
@pytest.mark.parametrize("gravity", [False, True])
def test_acceptance_targets_on_100_random_configurations(gravity: bool) -> None:
    """The acceptance figures: K = 3, N = 10, 100 random feasible configurations."""
    p = ArmParams(n_segments=3, n_bodies=10, gravity=gravity)
    ctrl = ShapeController(Simulation(params=p)) if gravity else None
    q = random_configurations(p, 100, np.random.default_rng(0), controller=ctrl)
    report = evaluate(q, params=p)
    if gravity:
        assert report["closed_loop_tip_error_pct"]["max"] <= 0.5
    else:
        assert report["open_loop_tip_error_pct"]["mean"] <= 2.0
        assert report["open_loop_tip_error_pct"]["max"] <= 4.0
        assert report["closed_loop_tip_error_pct"]["max"] <= 0.2
        assert report["backbone_deviation_pct"]["max"] <= 2.0


def test_gravity_reachable_only_when_held_and_the_saturating_chamber_is_named() -> None:
    """With gravity the closed loop's outcome decides reachability; a chamber at its bound is named."""
    from stiffflop_mj.physics.control import q_from_pressures

    p = ArmParams(n_segments=1, n_bodies=5, gravity=True)
    held = q_from_pressures(p, np.array([0.5, 0.3, 0.3]))
    # one chamber only: gravity (along the hanging arm) elongates it, so the other two would need suction
    suction = q_from_pressures(p, np.array([0.9, 0.0, 0.0]))
    report = evaluate(np.stack([held, suction]), params=p, drive_max_s=3.0)
    ok, bad = report["per_config"]
    assert ok["reachable"] and ok["reason"] is None and ok["closed_loop_converged"]
    assert ok["closed_loop_tip_error_pct"] <= 0.05
    assert not bad["reachable"] and "chamber" in bad["reason"] and "at 0" in bad["reason"]
    assert report["reachable"] == 1 and report["not_reachable"] == [{"index": 1, "reason": bad["reason"]}]
    assert report["reachable_closed_loop_tip_error_pct"]["max"] == pytest.approx(ok["closed_loop_tip_error_pct"])
    for row in report["per_config"]:  # a reachable configuration is one the closed loop held
        assert row["reachable"] == (row["closed_loop_converged"] and row["reason"] is None)


def test_cli_builds_the_arm_from_a_calibrated_module(tmp_path: Path) -> None:
    from stiffflop_mj.physics.module import ModuleParams, arm_params_from_module, write_module_json

    module = ModuleParams(bend_stiffness_nm_per_rad=0.04, axial_stiffness_n_per_m=400.0)
    params = write_module_json(module, tmp_path / "module.json")
    out = tmp_path / "r.json"
    assert main(["consistency", "--params", str(params), "--n", "2", "--segments", "1", "--bodies", "5",
                 "--json", str(out)]) == 0
    report = json.loads(out.read_text())
    arm = arm_params_from_module(module, n_segments=1)
    assert report["rest_length_m"] == pytest.approx(module.length_m) == pytest.approx(arm.rest_length_m)
    assert report["closed_loop_tip_error_pct"]["max"] <= 0.2
    bad = tmp_path / "bad.json"
    bad.write_text("[]")
    assert main(["consistency", "--params", str(bad), "--n", "1"]) == 2
