"""The experiment settings: validated once, the same for the CLI, sweeps and scripts; --quick; --help."""

from __future__ import annotations

import argparse
import re
from pathlib import Path

import pytest

from stiffflop_mj.cli import experiment as cli_experiment
from stiffflop_mj.cli import sweep as cli_sweep
from stiffflop_mj.cli.main import main
from stiffflop_mj.experiments.registry import EXPERIMENTS, QUICK
from stiffflop_mj.experiments.settings import MAX_LINKS, ExperimentSettings, build_settings
from stiffflop_mj.transfer.task import default_task_path


def test_defaults_follow_the_experiment_and_quick_is_a_fixed_small_setting() -> None:
    s = ExperimentSettings("generalize", workers=1)
    spec = EXPERIMENTS["generalize"]
    assert (s.runs, s.iterations, s.backend) == (spec.runs, spec.iterations, "physics")
    assert s.task_paths == tuple(str(default_task_path(t)) for t in spec.tasks)
    assert list(s.tasks) == list(spec.tasks)
    q = build_settings("tip", quick=True, workers=1)
    assert (q.backend, q.runs, q.iterations) == (QUICK.backend, QUICK.runs, QUICK.iterations)
    assert build_settings("tip", quick=True, runs=1, iterations=None, workers=1).runs == 1  # given wins


@pytest.mark.parametrize(
    ("kw", "message"),
    [
        ({"runs": 0}, "--runs: must be >= 1, got 0"),
        ({"iterations": -1}, "--iterations: must be >= 0, got -1"),
        ({"workers": 0}, "--workers: must be >= 1, got 0"),
        ({"n_links": 0}, "--n-links: must be >= 1, got 0"),
        ({"n_links": 50}, f"--n-links 50: at most {MAX_LINKS} segments (a 2.50 m arm of 50 segments"),
        ({"backend": "gpu"}, "--backend: one of physics, pneumatic, kinematic, got 'gpu'"),
        ({"credit": "x"}, "--credit: one of phase, episode, got 'x'"),
        ({"floor_scale_min": 2.0}, "--floor-scale-min: must be a number in (0, 1], got 2.0"),
    ],
)
def test_bad_values_are_refused_with_the_option_named(kw: dict, message: str) -> None:
    with pytest.raises(ValueError) as err:
        ExperimentSettings("tip", **{"workers": 1, **kw})
    assert message in str(err.value) and "\n" not in str(err.value)


def test_an_arm_too_short_for_the_task_is_refused_with_the_reason() -> None:
    with pytest.raises(ValueError) as err:
        ExperimentSettings("tip", n_links=1, workers=1)
    text = str(err.value)
    assert text.startswith(str(default_task_path("tip")))
    assert "m from the arm's base, beyond the tip's reach of 0.090 m" in text
    assert "--n-links 1 (segments of 0.05 m) cannot reach it" in text
    with pytest.raises(ValueError, match="beyond the mid-point's reach"):
        ExperimentSettings("midpoint", n_links=1, workers=1)  # the mid-point has half the links


def test_cli_refuses_a_bad_arm_before_any_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    for n in ("1", "50"):
        assert main(["experiment", "tip", "--quick", "--n-links", n, "--out", str(tmp_path / "o")]) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("stiffflop experiment: error: ") and "--n-links" in err and len(err.splitlines()) == 1
    assert not (tmp_path / "o").exists()


def _parser(module) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="stiffflop x")
    module.add_arguments(parser)
    return parser


@pytest.mark.parametrize("module", [cli_experiment, cli_sweep])
def test_help_shows_every_default(module) -> None:
    parser = _parser(module)
    text = parser.format_help()
    for action in parser._actions:  # noqa: SLF001 - argparse's list of options
        if not action.option_strings or action.nargs == 0:  # positionals and on/off flags
            continue
        flag = action.option_strings[-1]
        block = re.search(rf"^  {re.escape(flag)}\b.*?(?=^  -|\Z)", text, flags=re.M | re.S)
        assert block is not None, flag
        assert "default" in block.group(0), f"{flag}: {block.group(0)}"


def test_sweep_offers_every_experiment_option_with_the_same_defaults() -> None:
    exp = vars(_parser(cli_experiment).parse_args(["tip"]))
    swp = vars(_parser(cli_sweep).parse_args([]))
    for opt in cli_experiment.SETTING_OPTIONS + cli_experiment.RUN_OPTIONS:
        dest = opt.flag[2:].replace("-", "_")
        assert dest in swp and swp[dest] == exp[dest], opt.flag
    args = _parser(cli_sweep).parse_args(["--credit", "episode", "--floor", "fixed", "--policy-space", "q",
                                          "--workers", "1"])  # fmt: skip
    values = cli_experiment.setting_values(args)
    assert (values["credit"], values["floor"], values["policy_space"]) == ("episode", "fixed", "q")


def test_plan_smoothing_reaches_the_physics_backend_and_keeps_a_default_run_s_hash() -> None:
    """--plan-smoothing: refused off the physics backend and out of [0, 1] s; given, it is in config.json,
    changes the hash and sets the physics backend's smoothing; not given, the hash is a default run's."""
    from stiffflop_mj.experiments.jobs import shared_backend
    from stiffflop_mj.experiments.plan import config_dict

    for kw, message in (({"backend": "kinematic", "plan_smoothing_s": 0.05}, "applies to the physics backend"),
                        ({"plan_smoothing_s": -0.1}, "--plan-smoothing: seconds in [0, 1]"),
                        ({"plan_smoothing_s": float("inf")}, "--plan-smoothing: seconds in [0, 1]")):
        with pytest.raises(ValueError, match=re.escape(message)):
            ExperimentSettings("midpoint", workers=1, **kw)
    default = config_dict(ExperimentSettings("tip", workers=1))
    same = config_dict(ExperimentSettings("tip", workers=1, plan_smoothing_s=None))
    given = config_dict(ExperimentSettings("tip", workers=1, plan_smoothing_s=0.05))
    assert "plan_smoothing_s" not in default and default["config_hash"] == same["config_hash"]
    # a default run's hash is the one it had before the option existed (its outputs still resume)
    import hashlib
    import json

    from stiffflop_mj.experiments.plan import RERUN_KEYS
    optional = ("plan_smoothing_s", "planner_iters", "planner_rounds", "init_keep_out", "init_anchored",
                "init_keep_out_search", "init_midpoint_adapt", "init_midpoint_subsets")
    paper_start = config_dict(ExperimentSettings("tip", workers=1, init="demo"))
    before = {k: paper_start.get(k) for k in RERUN_KEYS if k not in optional}
    expected = hashlib.sha256(json.dumps(before, sort_keys=True, separators=(",", ":")).encode()).hexdigest()
    assert paper_start["config_hash"] == expected and "planner_iters" not in default
    assert given["plan_smoothing_s"] == 0.05 and given["config_hash"] != default["config_hash"]
    # the mid-point planner's iterations define a mid-point experiment: a folder of another count does not resume
    from stiffflop_mj.transfer.midpoint import PLANNER_ITERS

    mid = config_dict(ExperimentSettings("midpoint", workers=1))
    assert mid["planner_iters"] == PLANNER_ITERS
    other = {**mid, "planner_iters": 6}
    from stiffflop_mj.experiments.plan import config_hash

    assert config_hash(other) != mid["config_hash"]
    assert mid["planner_rounds"] == [2, 8] and "planner_rounds" not in default
    assert config_hash({**mid, "planner_rounds": [2, 2]}) != mid["config_hash"]
    # the adapted start keeps the body off the sphere: a tip or generalize folder from before does not resume;
    # the paper's start and the mid-point experiment keep their hashes
    gen = config_dict(ExperimentSettings("generalize", workers=1))
    assert gen["init_keep_out"] is True and default["init_keep_out"] is True and "init_keep_out" not in mid
    assert mid["init_midpoint_adapt"] is True and "init_midpoint_adapt" not in gen
    # the mid-point's start chosen among the subsets of its via-points: a folder from before does not resume
    assert mid["init_midpoint_subsets"] is True and "init_midpoint_subsets" not in gen
    assert config_hash({k: v for k, v in mid.items() if k != "init_midpoint_subsets"}) != mid["config_hash"]
    assert "init_midpoint_subsets" not in config_dict(ExperimentSettings("midpoint", workers=1, init="demo"))
    assert "init_keep_out" not in config_dict(ExperimentSettings("generalize", workers=1, init="demo"))
    assert config_hash({k: v for k, v in gen.items() if k != "init_keep_out"}) != gen["config_hash"]
    s = ExperimentSettings("midpoint", workers=1, plan_smoothing_s=0.05)
    arm = s.arm()
    backend = shared_backend("physics", arm, 4.0, 10, smoothing_s=0.05)
    assert backend.smoothing_s == 0.05
    assert shared_backend("physics", arm, 4.0, 10).smoothing_s == 0.15


def test_no_scene_is_refused_where_there_is_no_scene(capsys) -> None:
    """--no-scene changes only the physics mid-point experiment; elsewhere the command refuses it."""
    for argv in (["tip", "--quick"], ["midpoint", "--backend", "kinematic"], ["tip"]):
        assert main(["experiment", *argv, "--no-scene", "--runs", "1", "--iterations", "1"]) == 2
        assert "--no-scene applies to the mid-point experiment on the physics backend" in capsys.readouterr().err
    assert ExperimentSettings("midpoint", workers=1, scene=False).in_scene is False
