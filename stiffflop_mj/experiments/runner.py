"""Running an experiment: plan, run every sub-experiment's runs on an executor, write files and summaries.

A run is a pure function of (config, seed): runs are spread over worker processes (or Ray), checkpointed
after every trial, and ``resume=True`` continues them to the same result as an uninterrupted experiment.
The file layout is described in ``experiments.outputs``.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Any

from stiffflop_mj.experiments.executors import execute_runs
from stiffflop_mj.experiments.jobs import shared_backend
from stiffflop_mj.experiments.outputs import write_json, write_outputs
from stiffflop_mj.experiments.plan import Plan, SubPlan, open_plan, plan_experiment
from stiffflop_mj.experiments.progress import RunProgress
from stiffflop_mj.experiments.results import RunSet
from stiffflop_mj.experiments.settings import ExperimentSettings
from stiffflop_mj.experiments.summary import summarize, variants_summary

__all__ = ["execute_experiment", "finish_experiment", "finish_sub_experiment", "print_warnings"]


def print_warnings(label: str, warnings: tuple[str, ...]) -> None:
    """A sub-experiment's warnings (``SubPlan.warnings``), one "warning: LABEL: ..." line each on stderr,
    before its runs."""
    for line in warnings:
        print(f"warning: {label}: {line}", file=sys.stderr)


def finish_sub_experiment(settings: ExperimentSettings, sub: SubPlan, runs: RunSet, wall_s: float) -> dict[str, Any]:
    """Files, figures and the summary of one sub-experiment from its runs."""
    job = sub.jobs[0]
    run_backend = job.backend()
    # the video shows what the arm is commanded: the plan projected by the arm alone's backend
    plain = shared_backend(settings.backend, sub.prepared.arm, sub.task.duration_s, job.config.n_per_link,
                           smoothing_s=settings.plan_smoothing_s)
    figures = write_outputs(settings, sub.task, sub.prepared, sub.initial, sub.q_init, sub.body_init, runs,
                            sub.out, backend=plain, planner=job.planner(run_backend),
                            tip_command=sub.control.tip_command)  # fmt: skip
    summary = summarize(settings, sub.task, sub.prepared, sub.initial, runs, wall_s, reference=sub.reference)
    summary.update(sub.control.figures(runs.records, sub.reference, sub.prepared.arm.length_m))
    summary["warnings"] = list(sub.warnings)
    summary["figures"] = figures
    write_json(sub.out / "summary.json", summary)
    return summary


def finish_experiment(plan: Plan, summaries: dict[str, Any]) -> dict[str, Any]:
    """The experiment's summary.json: the one sub-experiment's, or the variants side by side."""
    wall = time.perf_counter() - plan.t_start
    if len(summaries) == 1:
        summary = next(iter(summaries.values()))
        summary["wall_time_s"] = wall
    else:
        summary = variants_summary(plan.settings, summaries, wall)
    summary["resumed"] = plan.action == "resume"  # wall_time_s is then this call's only
    write_json(plan.out / "summary.json", summary)
    return summary


def execute_experiment(
    settings: ExperimentSettings,
    out: Path,
    *,
    resume: bool = False,
    overwrite: bool = False,
    executor: str = "local",
    address: str | None = None,
) -> dict[str, Any]:
    """Run every sub-experiment (one per task) and write its files; returns the summary (summary.json)."""
    plan = plan_experiment(settings, out, resume=resume, overwrite=overwrite)
    open_plan(plan)
    summaries: dict[str, Any] = {}
    for sub in plan.subs:
        print_warnings(sub.name, sub.warnings)
        t0 = time.perf_counter()
        progress = RunProgress(len(sub.jobs), int(settings.iterations or 0) + 1, label=sub.name,
                               enabled=settings.progress)  # fmt: skip
        try:
            outcomes = execute_runs(sub.jobs, int(settings.workers or 1), progress, executor=executor,
                                    address=address)  # fmt: skip
        finally:
            progress.close()
        runs = RunSet.from_outcomes(outcomes, {pos: job.index for pos, job in enumerate(sub.jobs)})
        summaries[sub.name] = finish_sub_experiment(settings, sub, runs, time.perf_counter() - t0)
    return finish_experiment(plan, summaries)
