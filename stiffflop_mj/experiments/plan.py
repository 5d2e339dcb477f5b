"""Planning an experiment: everything before its runs, computed before any file is written.

``plan_experiment`` checks the output folder, reads or records the demonstration, learns what the
controlled point's strategy learns from it and builds the jobs of every sub-experiment (one per task);
``open_plan`` then creates the folder and writes config.json and demo.csv. A refused start therefore
leaves nothing behind.
"""

from __future__ import annotations

import hashlib
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from stiffflop_mj import __version__
from stiffflop_mj.experiments.jobs import RunJob, shared_backend
from stiffflop_mj.experiments.outputs import check_out, open_out, write_json
from stiffflop_mj.experiments.points import PointControl
from stiffflop_mj.experiments.settings import ExperimentSettings, run_seeds
from stiffflop_mj.transfer.demonstration import Demonstration, read_demo_csv, write_demo_csv
from stiffflop_mj.transfer.objectives import Evaluation
from stiffflop_mj.transfer.refinement import Prepared, evaluate_policy
from stiffflop_mj.transfer.task import Task

__all__ = ["RERUN_KEYS", "Plan", "SubPlan", "config_dict", "config_hash", "load_demonstration", "open_plan",
           "plan_experiment"]  # fmt: skip

# what makes two experiments the same (config.json's other entries describe the run, e.g. the versions)
RERUN_KEYS = ("experiment", "backend", "runs", "iterations", "seed", "n_links", "rest_length_m", "point",
              "scene", "tasks", "demo_path", "method", "init", "refinement", "plan_smoothing_s",
              "planner_iters", "planner_rounds", "init_keep_out", "init_anchored", "init_keep_out_search",
              "init_midpoint_adapt", "init_midpoint_subsets")  # fmt: skip


def config_dict(settings: ExperimentSettings) -> dict[str, Any]:
    """config.json: everything needed to rerun the experiment, with the hash of what defines it."""
    import mujoco

    config: dict[str, Any] = {
        "experiment": settings.experiment,
        "backend": settings.backend,
        "runs": settings.runs,
        "iterations": settings.iterations,
        "seed": settings.seed,
        "run_seeds": run_seeds(settings.seed, int(settings.runs or 0)),
        "n_links": settings.n_links,
        "rest_length_m": settings.rest_length_m,
        "point": settings.spec.point,
        "scene": settings.in_scene,
        "task_paths": list(settings.task_paths),
        "tasks": {k: t.to_dict() for k, t in settings.tasks.items()},
        "demo_path": settings.demo_path,
        "method": settings.method,
        "init": settings.init,
        "refinement": settings.refinement().to_dict(),
        "version": {"stiffflop_mj": __version__, "mujoco": mujoco.__version__, "numpy": np.__version__},
    }
    if settings.plan_smoothing_s is not None:  # absent when not given: the hash of a default run is kept
        config["plan_smoothing_s"] = float(settings.plan_smoothing_s)
    if settings.point.planner_iters is not None:  # the mid-point planner's iterations change its results
        config["planner_iters"] = settings.point.planner_iters
    if settings.point.planner_rounds is not None:  # so do its rounds (least, most; MidpointPlanner)
        config["planner_rounds"] = list(settings.point.planner_rounds)
    if settings.init == "adapt" and settings.spec.point != "midpoint":
        config["init_keep_out"] = True  # the adapted start keeps the body off the sphere (transfer.retarget)
        config["init_anchored"] = True  # ... and its policy passes the via-points (transfer.start.initial_policy)
        config["init_keep_out_search"] = True  # ... its keep-out's margin searched (transfer.start)
    if settings.init == "adapt" and settings.spec.point == "midpoint":
        config["init_midpoint_adapt"] = True  # the mid-point's start moved onto the via-points (prepare_midpoint)
        config["init_midpoint_subsets"] = True  # ... onto the best-scored subset of them (midpoint.displaced_start)
    config["config_hash"] = config_hash(config)
    return config


def config_hash(config: dict[str, Any]) -> str:
    """SHA-256 of the entries that define an experiment (those of ``RERUN_KEYS`` that ``config`` has: an
    option written only where given, ``plan_smoothing_s``, leaves a default run's hash as it was), as
    canonical JSON."""
    canonical = json.dumps({k: config[k] for k in RERUN_KEYS if k in config}, sort_keys=True,
                           separators=(",", ":"))
    return hashlib.sha256(canonical.encode()).hexdigest()


def load_demonstration(settings: ExperimentSettings, demo_task: Task) -> Demonstration:
    """The user's CSV, or a recording on the demonstrator arm for the demonstration task (seeded)."""
    if settings.demo_path is not None:
        return read_demo_csv(settings.demo_path)
    from stiffflop_mj.transfer.demonstrator import record_demonstration

    arm = settings.arm()
    return record_demonstration(demo_task, seed=settings.seed, rest_tip_m=arm.forward(arm.rest_q())[0],
                                task_reference=settings.demo_task_path).demonstration


@dataclass(frozen=True, eq=False)
class SubPlan:
    """One sub-experiment (one task) ready to run: its jobs, its controlled point's control, the initial
    policy's evaluation, motion (T, D) and body (T, P, 3), the paper's start's evaluation (``initial``
    itself unless the initial policy was adapted to the task) and what the runs are not expected to meet, one
    line each (``PointControl.warnings``)."""

    name: str
    task: Task
    prepared: Prepared
    control: PointControl
    out: Path
    jobs: list[RunJob]
    initial: Evaluation
    q_init: np.ndarray
    body_init: np.ndarray
    reference: Evaluation
    warnings: tuple[str, ...] = ()


@dataclass(frozen=True, eq=False)
class Plan:
    """An experiment ready to run: settings, folder (and what to do with it), config, demonstration and
    sub-experiments."""

    settings: ExperimentSettings
    out: Path
    action: str
    config: dict[str, Any]
    demo: Demonstration
    subs: list[SubPlan]
    t_start: float


def plan_experiment(settings: ExperimentSettings, out: Path, *, resume: bool = False, overwrite: bool = False) -> Plan:
    """Everything before the runs, without writing a file (``open_plan`` writes)."""
    t_start = time.perf_counter()
    config = config_dict(settings)
    # the user's file is read (and a malformed one refused) first; a recording only once the folder is checked
    demo = read_demo_csv(settings.demo_path) if settings.demo_path is not None else None
    action = check_out(out, config, RERUN_KEYS, resume=resume, overwrite=overwrite)
    demo = demo if demo is not None else load_demonstration(settings, settings.demo_task)
    rconf, arm, tasks = settings.refinement(), settings.arm(), settings.tasks
    backend = shared_backend(settings.backend, arm, settings.demo_task.duration_s, rconf.n_per_link,
                             smoothing_s=settings.plan_smoothing_s)
    prepared = settings.point.prepare(arm, settings.demo_task, tasks, demo, rconf, settings.seed, backend,
                                      str(settings.init))
    seeds = run_seeds(settings.seed, int(settings.runs or 0))
    subs = []
    for name, task in tasks.items():
        sub_out = out if len(tasks) == 1 else out / name
        prep, control = prepared[name]
        scene = settings.scene_params(task)
        jobs = [RunJob(index=i, seed=sd, task=task, prepared=prep, config=rconf, backend_name=settings.backend,
                       run_dir=str(sub_out / "runs" / f"run_{i:03d}"), config_hash=config["config_hash"],
                       control=control, scene=scene, smoothing_s=settings.plan_smoothing_s)
                for i, sd in enumerate(seeds)]  # fmt: skip
        run_backend = jobs[0].backend()
        planner = jobs[0].planner(run_backend)
        initial, q_init, body_init = evaluate_policy(prep, task, prep.policy0, run_backend, rconf, planner=planner)
        paper = prep.paper_start
        reference = initial if paper is None else evaluate_policy(paper, task, paper.policy0, run_backend, rconf,
                                                                  planner=planner)[0]  # fmt: skip
        warnings = tuple(control.warnings(reference, arm.length_m))
        subs.append(SubPlan(name, task, prep, control, sub_out, jobs, initial, q_init, body_init, reference,
                            warnings))  # fmt: skip
    return Plan(settings, out, action, config, demo, subs, t_start)


def open_plan(plan: Plan) -> None:
    """Create the experiment's folders and write config.json (unless resuming) and demo.csv."""
    open_out(plan.out, plan.action)
    for sub in plan.subs:
        sub.out.mkdir(parents=True, exist_ok=True)
    write_demo_csv(plan.demo, plan.out / "demo.csv")
    if plan.action != "resume":
        write_json(plan.out / "config.json", plan.config)
