"""Experiments: the registry, settings, planning, runs, executors, checkpoints, summaries, files and sweeps."""

from stiffflop_mj.experiments.checkpoints import RunIdentity, load_checkpoint, load_result, save_checkpoint, save_result
from stiffflop_mj.experiments.executors import EXECUTORS, execute_runs, watch_parent
from stiffflop_mj.experiments.jobs import CHECKPOINT_INTERVAL_S, RunJob, report_to, run_job, shared_backend
from stiffflop_mj.experiments.outputs import check_out, check_writable, open_out, write_json, write_outputs, write_video
from stiffflop_mj.experiments.plan import (
    RERUN_KEYS,
    Plan,
    SubPlan,
    config_dict,
    config_hash,
    load_demonstration,
    open_plan,
    plan_experiment,
)
from stiffflop_mj.experiments.points import (
    POINTS,
    ControlledPoint,
    MidpointControl,
    MidpointPoint,
    PointControl,
    TipControl,
    TipPoint,
)
from stiffflop_mj.experiments.progress import RunProgress
from stiffflop_mj.experiments.registry import EXPERIMENTS, QUICK, ExperimentSpec, QuickSetting
from stiffflop_mj.experiments.results import RunOutcome, RunRecord, RunSet, SceneMeasures
from stiffflop_mj.experiments.runner import execute_experiment, finish_experiment, finish_sub_experiment
from stiffflop_mj.experiments.settings import MAX_LINKS, ExperimentSettings, build_settings, run_seeds
from stiffflop_mj.experiments.summary import one_line_summary, success_interval, summarize, variants_summary
from stiffflop_mj.experiments.sweep import SWEEP_FILES, Cell, execute_sweep, sweep_cells

__all__ = [
    "CHECKPOINT_INTERVAL_S",
    "EXECUTORS",
    "EXPERIMENTS",
    "MAX_LINKS",
    "POINTS",
    "QUICK",
    "RERUN_KEYS",
    "SWEEP_FILES",
    "Cell",
    "ControlledPoint",
    "ExperimentSettings",
    "ExperimentSpec",
    "MidpointControl",
    "MidpointPoint",
    "Plan",
    "PointControl",
    "QuickSetting",
    "RunIdentity",
    "RunJob",
    "RunOutcome",
    "RunProgress",
    "RunRecord",
    "RunSet",
    "SceneMeasures",
    "SubPlan",
    "TipControl",
    "TipPoint",
    "build_settings",
    "check_out",
    "check_writable",
    "config_dict",
    "config_hash",
    "execute_experiment",
    "execute_runs",
    "execute_sweep",
    "finish_experiment",
    "finish_sub_experiment",
    "load_checkpoint",
    "load_demonstration",
    "load_result",
    "one_line_summary",
    "open_out",
    "open_plan",
    "plan_experiment",
    "report_to",
    "run_job",
    "run_seeds",
    "save_checkpoint",
    "save_result",
    "shared_backend",
    "success_interval",
    "summarize",
    "sweep_cells",
    "variants_summary",
    "watch_parent",
    "write_json",
    "write_outputs",
    "write_video",
]
