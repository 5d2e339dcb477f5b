"""`stiffflop experiment NAME` and `stiffflop list`: skill-transfer experiments with their files.

Layout under ``--out`` (default ``out/<experiment>/``)::

    config.json      everything needed to rerun (settings, seeds, task, package and MuJoCo versions)
    demo.csv         the demonstration used
    returns.csv      run, iteration, return (iteration 0 = the retargeted initial policy)
    arrays.npz       mask, demonstration, initial and final motions, snapshots (allow_pickle=False)
    summary.json     the figures of the experiment
    runs/run_XXX/    per-run checkpoint (checkpoint.npz) and result (result.npz)
    *.png, video.mp4 figures and the best final policy

A run is a pure function of (config, seed): runs are spread over worker processes, checkpointed after
every trial, and ``--resume`` continues them to the same result as an uninterrupted experiment.
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing as mp
import os
import shutil
import sys
import threading
import time
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import Any

import numpy as np

from stiffflop_mj import __version__
from stiffflop_mj.kinematics.arm import ContinuumArm
from stiffflop_mj.transfer.backends import BACKENDS, Backend, make_backend
from stiffflop_mj.transfer.demonstration import Demonstration, read_demo_csv, write_demo_csv
from stiffflop_mj.transfer.objectives import Evaluation, sphere_avoidance
from stiffflop_mj.transfer.refinement import (
    CREDITS,
    FLOOR_RULES,
    FLOOR_SHAPES,
    POLICY_SPACES,
    Prepared,
    RefinementConfig,
    RunResult,
    RunState,
    evaluate_policy,
    prepare,
    run_refinement,
)
from stiffflop_mj.transfer.task import Task, default_task_path, load_task

__all__ = ["EXPERIMENTS", "ExperimentSpec", "execute_experiment"]


# --------------------------------------------------------------------------------------------------
# The registry
# --------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ExperimentSpec:
    """An experiment: its default task files (one sub-experiment each), protocol and controlled point."""

    name: str
    description: str
    tasks: tuple[str, ...]
    runs: int
    iterations: int
    demo_task: str | None = "tip"  # the task the demonstration is recorded on (None: the experiment's own)
    point: str = "tip"  # "tip" or "midpoint"


EXPERIMENTS: dict[str, ExperimentSpec] = {
    "tip": ExperimentSpec(
        "tip",
        "Paper §5.1: tip through two via-points, avoiding a sphere with the whole body; one irrelevant "
        "candidate via-point.",
        ("tip",),
        runs=30,
        iterations=300,
        demo_task=None,
    ),
    "generalize": ExperimentSpec(
        "generalize",
        "Paper Fig. 8: the via-points moved to new positions, refined with the same settings from the "
        "same demonstration.",
        ("generalize_1", "generalize_2", "generalize_3"),
        runs=30,
        iterations=300,
    ),
    "midpoint": ExperimentSpec(
        "midpoint",
        "Paper §5.2: the surgeon's cut at the tip; the mid-point learns to pass via-points in the nullspace "
        "while the body avoids a sphere (same demonstration as tip).",
        ("midpoint",),
        runs=20,
        iterations=850,
        point="midpoint",
    ),
}

QUICK = {"runs": 2, "iterations": 30}


# --------------------------------------------------------------------------------------------------
# CLI
# --------------------------------------------------------------------------------------------------
def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.epilog = "experiments:\n" + "\n".join(f"  {k:<12}{v.description}" for k, v in EXPERIMENTS.items())
    parser.add_argument("name", choices=sorted(EXPERIMENTS), metavar="NAME", help="experiment (see below)")
    parser.add_argument("--runs", type=int, help="independent runs (default: the paper's protocol)")
    parser.add_argument("--iterations", type=int, help="refinement trials per run")
    parser.add_argument("--backend", choices=BACKENDS,
                        help="physics (default), pneumatic (the analytic model within the chambers' range), kinematic")
    parser.add_argument("--seed", type=int, default=0, help="master seed (default 0)")
    parser.add_argument("--workers", type=int, default=None, help="worker processes (default: all cores)")
    parser.add_argument("--out", type=Path, help="output folder (default out/<experiment>)")
    parser.add_argument("--quick", action="store_true", help="small setting for CI: 2 runs x 30 trials, kinematic")
    parser.add_argument("--task", type=Path, action="append", help="task JSON (repeat for several variants)")
    parser.add_argument("--demo", type=Path, help="demonstration CSV (default: record one on the demonstrator)")
    parser.add_argument("--n-links", type=int, default=3, help="segments of the soft arm (default 3)")
    parser.add_argument("--credit", choices=CREDITS, default="phase",
                        help="phase (default): each policy component is refined on the rewards earned while it "
                             "acts; episode: the paper's Eq. 3 with the whole return")
    parser.add_argument("--floor", choices=FLOOR_RULES, default=None,
                        help="success (default with --credit phase): the exploration floor Sigma_0 widens by the "
                             "one-fifth success rule while trials keep improving; fixed (default with --credit "
                             "episode): Eq. 3's constant Sigma_0")
    parser.add_argument("--floor-scale-min", type=float, default=None, metavar="S",
                        help="with --floor success: the smallest scale of Sigma_0's std, in (0, 1] (default 1: "
                             "Sigma_0 is the minimum exploration; below 1 a stalled phase explores less than "
                             "Sigma_0, a finer finish near a via-point but less escape from the sphere)")
    parser.add_argument("--policy-space", choices=POLICY_SPACES, default=None,
                        help="pressure (default on the physics and pneumatic backends): the policy over the "
                             "chambers' pressures, where their range is a box (tip and generalize); q (default on "
                             "the kinematic backend and for midpoint, the paper's): over the segment tips Q_i")
    parser.add_argument("--floor-shape", choices=FLOOR_SHAPES, default=None,
                        help="shape of the exploration floor Sigma_0: motion (default for tip and generalize "
                             "with the phase credit), "
                             "isotropic in the tip's motion on the analytic model; isotropic in the search "
                             "parameters; policy, by the initial policy's own variances (default for midpoint)")
    parser.add_argument("--resume", action="store_true", help="continue an interrupted experiment in --out")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing experiment in --out")
    parser.add_argument("--no-video", action="store_true", help="skip the MP4 of the best final policy")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar (one line per run)")
    parser.add_argument("--no-scene", action="store_true",
                        help="midpoint, physics backend: the arm alone, without the trocar and the organs")


def add_list_arguments(parser: argparse.ArgumentParser) -> None:  # noqa: ARG001 - no options
    return None


def run_list(args: argparse.Namespace) -> int:  # noqa: ARG001
    for spec in EXPERIMENTS.values():
        print(f"{spec.name:<12}{spec.runs} runs x {spec.iterations} iterations  {spec.description}")
    return 0


def run(args: argparse.Namespace) -> int:
    spec = EXPERIMENTS[args.name]
    runs = args.runs if args.runs is not None else (QUICK["runs"] if args.quick else spec.runs)
    iterations = (
        args.iterations if args.iterations is not None else (QUICK["iterations"] if args.quick else spec.iterations)
    )
    backend = args.backend or ("kinematic" if args.quick else "physics")
    if runs < 1:
        raise ValueError(f"--runs: must be >= 1, got {runs}")
    if iterations < 0:
        raise ValueError(f"--iterations: must be >= 0, got {iterations}")
    if args.seed < 0:
        raise ValueError(f"--seed: must be >= 0, got {args.seed}")
    workers = args.workers if args.workers is not None else (os.cpu_count() or 1)
    if workers < 1:
        raise ValueError(f"--workers: must be >= 1, got {workers}")
    task_paths = [Path(p) for p in args.task] if args.task else [default_task_path(t) for t in spec.tasks]
    out = args.out or Path("out") / spec.name
    settings = ExperimentSettings(
        experiment=spec.name,
        backend=backend,
        runs=runs,
        iterations=iterations,
        seed=args.seed,
        workers=workers,
        n_links=args.n_links,
        credit=args.credit,
        floor=args.floor,
        floor_scale_min=args.floor_scale_min,
        policy_space=args.policy_space,
        floor_shape=args.floor_shape,
        task_paths=tuple(str(p) for p in task_paths),
        demo_path=None if args.demo is None else str(args.demo),
        point=spec.point,
        video=not args.no_video,
        progress=not args.no_progress,
        scene=spec.point == "midpoint" and not args.no_scene,
    )
    summary = execute_experiment(settings, out, resume=args.resume, overwrite=args.overwrite)
    print(one_line_summary(summary))
    return 0


# --------------------------------------------------------------------------------------------------
# Orchestration
# --------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ExperimentSettings:
    experiment: str
    backend: str
    runs: int
    iterations: int
    seed: int
    workers: int
    n_links: int = 3
    credit: str = "phase"
    floor: str | None = None
    floor_scale_min: float | None = None  # None: RefinementConfig's default
    policy_space: str | None = None  # None: "pressure" on the backends with the chambers' range, else "q"
    floor_shape: str | None = None  # None: RefinementConfig's default (motion; policy for the mid-point)
    rest_length_m: float = 0.05
    task_paths: tuple[str, ...] = ()
    demo_path: str | None = None
    point: str = "tip"
    video: bool = True
    progress: bool = True
    scene: bool = False

    def scene_params(self, task: Task) -> Any:
        """The surgical scene laid out around the task (physics mid-point experiment), or None."""
        if not self.scene or self.backend != "physics":
            return None
        from stiffflop_mj.physics.arm_model import ArmParams
        from stiffflop_mj.physics.scene import scene_for_task
        from stiffflop_mj.transfer.midpoint import cut_path

        points = np.vstack([cut_path(task), task.via_points_m]) if task.cut_m is not None else task.via_points_m
        return scene_for_task(points, arm_radius_m=0.5 * ArmParams().diameter_m)

    def refinement(self) -> RefinementConfig:
        point_s = None if self.point == "tip" else self.n_links / 2
        extra = {} if self.floor_scale_min is None else {"floor_scale_min": self.floor_scale_min}
        return RefinementConfig(iterations=self.iterations, point_s=point_s, credit=self.credit,
                                floor=self.floor, policy_space=self.resolved_policy_space(),
                                floor_shape=self.floor_shape, **extra)  # fmt: skip

    def resolved_policy_space(self) -> str:
        """The policy's coordinates: as given, else "pressure" for the tip experiments on the backends that
        hold only the chambers' range (physics, pneumatic: the range is a box there) and "q" otherwise
        (the kinematic model, and the mid-point policy, which is a backbone point's path)."""
        if self.policy_space is not None:
            return self.policy_space
        return "pressure" if self.point == "tip" and self.backend in ("physics", "pneumatic") else "q"

    def arm(self) -> ContinuumArm:
        return ContinuumArm(n_links=self.n_links, rest_length_m=self.rest_length_m)


def run_seeds(seed: int, runs: int) -> list[int]:
    """Per-run seeds from SeedSequence(seed).spawn(runs) (independent of the worker count)."""
    return [int(s.generate_state(1)[0]) for s in np.random.SeedSequence(seed).spawn(runs)]


def load_demonstration(settings: ExperimentSettings, demo_task: Task) -> Demonstration:
    """The user's CSV, or a recording on the demonstrator arm for the demonstration task (seeded)."""
    if settings.demo_path is not None:
        return read_demo_csv(settings.demo_path)
    from stiffflop_mj.transfer.demonstrator import record_demonstration

    rest_tip = settings.arm().forward(settings.arm().rest_q())[0]
    return record_demonstration(demo_task, seed=settings.seed, rest_tip_m=rest_tip).demonstration


def _config_dict(settings: ExperimentSettings, tasks: dict[str, Task]) -> dict[str, Any]:
    import mujoco

    return {
        "experiment": settings.experiment,
        "backend": settings.backend,
        "runs": settings.runs,
        "iterations": settings.iterations,
        "seed": settings.seed,
        "run_seeds": run_seeds(settings.seed, settings.runs),
        "n_links": settings.n_links,
        "rest_length_m": settings.rest_length_m,
        "point": settings.point,
        "scene": settings.scene and settings.backend == "physics",
        "task_paths": list(settings.task_paths),
        "tasks": {k: t.to_dict() for k, t in tasks.items()},
        "demo_path": settings.demo_path,
        "refinement": settings.refinement().to_dict(),
        "version": {"stiffflop_mj": __version__, "mujoco": mujoco.__version__, "numpy": np.__version__},
    }


_RERUN_KEYS = ("experiment", "backend", "runs", "iterations", "seed", "n_links", "rest_length_m", "point",
               "scene", "tasks", "demo_path", "refinement")  # fmt: skip


def _with_new_defaults(old: Any, new: dict[str, Any]) -> Any:
    """An older config's refinement settings with the settings added since at their defaults, when the new
    run keeps those defaults (so that an experiment started before a setting existed can be resumed)."""
    if not isinstance(old, dict):
        return old
    defaults = {f.name: f.default for f in fields(RefinementConfig)}
    added = {k: v for k, v in new.items() if k not in old and k in defaults and v == defaults[k]}
    return {**old, **added}


def _prepare_out(out: Path, config: dict[str, Any], *, resume: bool, overwrite: bool) -> bool:
    """Check ``out`` against --resume / --overwrite (clearing it for --overwrite) and create it. Returns
    whether config.json is still to be written: the caller writes it once planning has succeeded, so a
    start refused for bad input leaves no experiment behind that the next, corrected call would refuse."""
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out}: exists and is not a folder")
    cfg_path = out / "config.json"
    if cfg_path.exists():
        if resume:
            old = json.loads(cfg_path.read_text())
            old["refinement"] = _with_new_defaults(old.get("refinement"), config["refinement"])
            diff = [k for k in _RERUN_KEYS if old.get(k) != config.get(k)]
            if diff:
                raise ValueError(
                    f"--resume: {out} holds a different experiment (differs in {', '.join(diff)}); "
                    "use another --out or --overwrite"
                )
            return False
        if not overwrite:
            raise ValueError(f"{out} already holds an experiment; use --resume to continue it or --overwrite")
        shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)
    return True


def _write_json(path: Path, data: Any) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(data, indent=2, default=_json_default) + "\n")
    os.replace(tmp, path)


def _json_default(x: Any) -> Any:
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, np.integer | np.floating):
        return x.item()
    raise TypeError(type(x).__name__)


@dataclass
class SubPlan:
    """One sub-experiment (one task) ready to run: its jobs and the initial policy's evaluation."""

    name: str
    task: Task
    prepared: Prepared
    out: Path
    jobs: list[RunJob]
    initial: Evaluation
    q_init: np.ndarray
    body_init: np.ndarray
    collab: tuple[np.ndarray, np.ndarray] | None = None


@dataclass
class Plan:
    settings: ExperimentSettings
    out: Path
    subs: list[SubPlan]
    t_start: float


def _check_variants(demo_task: Task, tasks: dict[str, Task]) -> None:
    """Refuse a variant the mask and policy learned on ``demo_task`` do not fit: the mask has one column per
    candidate of the demonstration's task and one row per time step, and the policy spans its duration."""

    def shape(t: Task) -> str:
        return (f"{len(t.via_points_m)} via-point(s), {len(t.irrelevant_m)} irrelevant candidate(s), "
                f"{t.duration_s:g} s in {t.steps} steps")  # fmt: skip

    for path, task in tasks.items():
        same = (len(task.via_points_m) == len(demo_task.via_points_m)
                and len(task.irrelevant_m) == len(demo_task.irrelevant_m)
                and task.duration_s == demo_task.duration_s and task.steps == demo_task.steps)  # fmt: skip
        if not same:
            raise ValueError(f"{path}: a variant is refined with the mask and policy learned on the "
                             f"demonstration's task ({shape(demo_task)}); this one has {shape(task)}. Move "
                             "the points but keep their number and the timing, or run it as its own tip "
                             "experiment (stiffflop experiment tip --task FILE)")  # fmt: skip


def plan_experiment(settings: ExperimentSettings, out: Path, *, resume: bool = False, overwrite: bool = False) -> Plan:
    """Everything before the runs: the output folder, the demonstration, what is learned from it, and the
    jobs of every sub-experiment (one per task)."""
    t_start = time.perf_counter()
    if settings.point not in ("tip", "midpoint"):
        raise ValueError(f"point: 'tip' or 'midpoint', got {settings.point!r}")
    tasks = {Path(p).stem: load_task(p) for p in settings.task_paths}
    if len(tasks) != len(settings.task_paths):
        raise ValueError("--task: two task files share a name; give them distinct file names")
    spec = EXPERIMENTS[settings.experiment]
    if spec.demo_task is None:
        demo_task = tasks[next(iter(tasks))] if len(tasks) == 1 else load_task(default_task_path("tip"))
    else:
        demo_task = load_task(default_task_path(spec.demo_task))
    arm = settings.arm()
    point_reach_m = arm.reach_m if settings.point == "tip" else arm.reach_m / 2  # the mid-point: half the links
    rest_body = arm.backbone(arm.rest_q())[None]  # every motion starts and ends in the straight rest shape
    by_path = dict(zip(settings.task_paths, tasks.values(), strict=True))
    for path, task in by_path.items():
        try:
            task.check_reach(arm.reach_m, point_reach_m, point="tip" if settings.point == "tip" else "mid-point")
        except ValueError as err:
            raise ValueError(f"{path}: {err}") from None
        if sphere_avoidance(rest_body, task.sphere_center_m, task.sphere_radius_m)[0] == 0.0:
            raise ValueError(f"{path}: the sphere (center {task.sphere_center_m.tolist()}, radius "
                             f"{task.sphere_radius_m} m) holds part of the arm's straight rest shape (the base "
                             f"to [0, 0, {arm.length_m:.3g}] m), where every motion starts and ends: none can "
                             "avoid it")
    if settings.point == "tip":  # every variant is refined from what is learned on the demonstration's task
        _check_variants(demo_task, by_path)
    config = _config_dict(settings, tasks)
    # the user's file is read (and a malformed one refused) before the folder is touched; a recording after
    demo = read_demo_csv(settings.demo_path) if settings.demo_path is not None else None
    new_config = _prepare_out(out, config, resume=resume, overwrite=overwrite)
    demo = demo if demo is not None else load_demonstration(settings, demo_task)
    write_demo_csv(demo, out / "demo.csv")
    rconf = settings.refinement()
    # what is learned from the demonstration: on the demonstration's task, shared by every variant
    prepared = None
    if settings.point == "tip":  # retargeted within what this backend's arm can hold
        backend = _shared_backend(settings.backend, arm, demo_task.duration_s, rconf.n_per_link)
        prepared = prepare(arm, demo_task, demo, rconf, seed=settings.seed, backend=backend)
    seeds = run_seeds(settings.seed, settings.runs)
    subs = []
    for name, task in tasks.items():
        sub_out = out if len(tasks) == 1 else out / name
        sub_out.mkdir(parents=True, exist_ok=True)
        collab = None
        if prepared is None:  # mid-point control: the mask and policy depend on the task's cut
            from stiffflop_mj.transfer.midpoint import prepare_midpoint

            prep, tip, q_ref = prepare_midpoint(arm, task, demo, rconf, seed=settings.seed)
            collab = (tip, q_ref)
        else:
            prep = prepared
        scene = settings.scene_params(task)
        jobs = [
            RunJob(index=i, seed=sd, task=task, prepared=prep, config=rconf, backend=settings.backend, scene=scene,
                   run_dir=str(sub_out / "runs" / f"run_{i:03d}"),
                   tip_m=None if collab is None else collab[0], q_ref=None if collab is None else collab[1])
            for i, sd in enumerate(seeds)
        ]  # fmt: skip
        initial, q_init, body_init = evaluate_policy(prep, task, prep.policy0, _backend_for(jobs[0]), rconf)
        subs.append(SubPlan(name, task, prep, sub_out, jobs, initial, q_init, body_init, collab))
    if new_config:
        _write_json(out / "config.json", config)
    return Plan(settings, out, subs, t_start)


def finish_sub_experiment(
    settings: ExperimentSettings,
    sub: SubPlan,
    results: dict[int, dict[str, np.ndarray]],
    failures: dict[int, str],
    timing: np.ndarray,
    wall_s: float,
) -> dict[str, Any]:
    """Files, figures and the summary of one sub-experiment from its run results."""
    planner = None if sub.collab is None else _backend_for(sub.jobs[0])
    figures = write_outputs(settings, sub.name, sub.task, sub.prepared, sub.initial, sub.q_init, sub.body_init,
                            results, failures, sub.out, planner=planner)  # fmt: skip
    summary = summarize(settings, sub.task, sub.prepared, sub.initial, results, failures, timing, wall_s)
    if sub.collab is not None:
        summary.update(collaborative_figures(results, sub.collab[0]))
    summary["figures"] = figures
    _write_json(sub.out / "summary.json", summary)
    return summary


def finish_experiment(plan: Plan, summaries: dict[str, Any]) -> dict[str, Any]:
    settings = plan.settings
    wall = time.perf_counter() - plan.t_start
    if len(summaries) == 1:
        summary = next(iter(summaries.values()))
        summary["wall_time_s"] = wall
    else:
        summary = {
            "experiment": settings.experiment,
            "backend": settings.backend,
            "runs": settings.runs,
            "iterations": settings.iterations,
            "seed": settings.seed,
            "wall_time_s": wall,
            "arm_length_m": settings.arm().length_m,
            "variants": summaries,
            "success_rate_min": min(s["final"]["success_rate"] for s in summaries.values()),
        }
    _write_json(plan.out / "summary.json", summary)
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
    """Run every sub-experiment (one per task) and write its files; returns the summary dict."""
    plan = plan_experiment(settings, out, resume=resume, overwrite=overwrite)
    summaries: dict[str, Any] = {}
    for sub in plan.subs:
        t0 = time.perf_counter()
        progress = Progress(len(sub.jobs), settings.iterations + 1, label=sub.name, enabled=settings.progress)
        results, failures, timing = execute_runs(sub.jobs, settings.workers, progress, executor=executor,
                                                 address=address)  # fmt: skip
        progress.close()
        summaries[sub.name] = finish_sub_experiment(settings, sub, results, failures, timing,
                                                    time.perf_counter() - t0)  # fmt: skip
    return finish_experiment(plan, summaries)


# --------------------------------------------------------------------------------------------------
# Runs (in worker processes)
# --------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class RunJob:
    index: int
    seed: int
    task: Task
    prepared: Prepared
    config: RefinementConfig
    backend: str
    run_dir: str
    tip_m: np.ndarray | None = None  # mid-point control: the surgeon's tip command (T, 3)
    q_ref: np.ndarray | None = None  # and the reference solution the nullspace solve starts from
    scene: Any = None  # SceneParams: the physics arm runs in the surgical scene
    key: int = 0  # identifies the run among those of one call to execute_runs (progress, results)


CHECKPOINT_INTERVAL_S = 0.1
_BACKENDS: dict[tuple[str, int, float, float], Backend] = {}
_QUEUE: Any = None


def _watch_parent(parent_pid: int, *, poll_s: float = 0.5, exit_fn: Callable[[int], Any] = os._exit) -> None:
    """Block until the process that started this worker is gone, then exit: a killed experiment must not
    leave workers running on (they would keep writing checkpoints into a folder being resumed)."""
    while os.getppid() == parent_pid:
        time.sleep(poll_s)
    exit_fn(1)


def _worker_init(queue: Any, parent_pid: int | None = None) -> None:
    global _QUEUE
    _QUEUE = queue
    if parent_pid is not None:
        threading.Thread(target=_watch_parent, args=(parent_pid,), daemon=True).start()


def _shared_backend(name: str, arm: ContinuumArm, duration_s: float, n_per_link: int, scene: Any = None) -> Backend:
    """One backend per kind, arm and scene in a process (the physics one holds a compiled model)."""
    key = (name, arm.n_links, arm.rest_length_m, duration_s, n_per_link, scene)
    if key not in _BACKENDS:
        _BACKENDS[key] = make_backend(name, arm, duration_s=duration_s, n_per_link=n_per_link, scene=scene)
    return _BACKENDS[key]


def _backend_for(job: RunJob) -> Backend:
    inner = _shared_backend(job.backend, job.prepared.arm, job.task.duration_s, job.config.n_per_link, job.scene)
    if job.tip_m is None or job.q_ref is None or job.config.point_s is None:
        return inner
    from stiffflop_mj.transfer.midpoint import CollaborativeBackend

    return CollaborativeBackend(inner, job.tip_m, job.q_ref, job.config.point_s, job.task.duration_s)


class _TimedBackend:
    """Wraps a backend to account simulation time separately from learning time."""

    def __init__(self, inner: Backend) -> None:
        self.inner = inner
        self.name = inner.name
        self.arm = inner.arm
        self.smoothing_s = inner.smoothing_s
        self.seconds = 0.0

    def execute(self, q_traj: Any) -> Any:
        t = time.perf_counter()
        try:
            return self.inner.execute(q_traj)
        finally:
            self.seconds += time.perf_counter() - t

    def limits(self, q_traj: Any = None) -> Any:
        return self.inner.limits(q_traj)

    def project(self, q_traj: Any) -> Any:
        return self.inner.project(q_traj)


def _save_npz(path: Path, **arrays: Any) -> None:
    tmp = path.with_name(path.stem + ".tmp.npz")
    np.savez(tmp, **arrays)
    os.replace(tmp, path)


def _state_to_arrays(state: RunState, sim_s: float, total_s: float) -> dict[str, Any]:
    """A run's state as flat npz arrays (the optimizer's state dict is arrays, ints and strings)."""
    arrays: dict[str, Any] = {f"opt_{k}": np.asarray(v) for k, v in state.optimizer.items()}
    arrays.update(
        returns=np.asarray(state.returns, dtype=float),
        snapshot_iters=np.asarray(state.snapshot_iters, dtype=int),
        snapshot_rewards=np.asarray(state.snapshot_rewards, dtype=float),
        time_s=np.array([sim_s, total_s]),
    )
    return arrays


def _state_from_arrays(data: Any) -> tuple[RunState, float, float]:
    opt = {k[4:]: data[k] for k in data.files if k.startswith("opt_")}
    for k, v in opt.items():
        if v.ndim == 0:
            opt[k] = v.item()
    state = RunState(
        optimizer=opt,
        returns=[float(x) for x in data["returns"]],
        snapshot_iters=[int(x) for x in data["snapshot_iters"]],
        snapshot_rewards=[np.asarray(x) for x in data["snapshot_rewards"]],
    )
    sim_s, total_s = (float(x) for x in data["time_s"])
    return state, sim_s, total_s


def run_job(job: RunJob) -> dict[str, Any]:
    """One run with per-trial checkpoints; returns a small dict (the arrays go to result.npz)."""
    run_dir = Path(job.run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    result_path = run_dir / "result.npz"
    if result_path.exists():
        with np.load(result_path, allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files}
        return {"key": job.key, "status": "done", "time_s": arrays["time_s"].tolist(), "arrays": arrays}
    ckpt = run_dir / "checkpoint.npz"
    state, sim_s, total_s = None, 0.0, 0.0
    if ckpt.exists():
        with np.load(ckpt, allow_pickle=False) as data:
            state, sim_s, total_s = _state_from_arrays(data)
    backend = _TimedBackend(_backend_for(job))
    backend.seconds = sim_s
    t_run = time.perf_counter() - total_s

    last_save = [0.0]

    def on_iteration(st: RunState) -> None:
        # checkpoint after every trial, but at most every CHECKPOINT_INTERVAL_S: a physics trial takes
        # longer than that (so it loses at most the trial in flight); fast kinematic trials lose < 0.1 s
        now = time.perf_counter()
        if now - last_save[0] >= CHECKPOINT_INTERVAL_S or st.iteration > job.config.iterations:
            _save_npz(ckpt, **_state_to_arrays(st, backend.seconds, now - t_run))
            last_save[0] = now
        if _QUEUE is not None:
            _QUEUE.put((job.key, st.iteration, st.returns[-1]))

    from stiffflop_mj.physics.sim import SimulationDiverged

    try:
        res = run_refinement(job.prepared, job.task, job.config, job.seed, backend, state=state,
                             on_iteration=on_iteration)  # fmt: skip
    except SimulationDiverged as err:
        return {"key": job.key, "status": "failed", "error": str(err)}
    timing = np.array([backend.seconds, time.perf_counter() - t_run])
    arrays = {**result_arrays(res), **_scene_arrays(backend), "time_s": timing}
    _save_npz(result_path, **arrays)
    return {"key": job.key, "status": "done", "time_s": timing.tolist(), "arrays": arrays}


def _scene_arrays(backend: Any) -> dict[str, Any]:
    """The scene's measurements of the last executed motion (the final policy's), if any: the largest
    arm-organ contact force per organ [N] (organ names sorted) and the base's trocar error [m]."""
    while hasattr(backend, "inner"):
        backend = backend.inner
    if getattr(backend, "scene", None) is None or not backend.last_contact_n:
        return {}
    names = sorted(backend.last_contact_n)
    return {
        "final_contact_organs": np.array(names),
        "final_contact_n": np.array([backend.last_contact_n[k] for k in names]),
        "final_trocar_error_m": np.array(backend.last_trocar_error_m),
    }


def result_arrays(res: RunResult) -> dict[str, Any]:
    ev = res.final
    return {
        "seed": np.array(res.seed),
        "returns": res.returns,
        "final_theta": res.final_theta,
        "final_q": res.final_q,
        "final_body": res.final_body,
        "final_rewards": ev.rewards,
        "final_return": np.array(ev.ret),
        "final_via_m": ev.via_point_distance_m,
        "final_irrelevant_m": ev.irrelevant_distance_m,
        "final_violation_steps": np.array(ev.violation_steps),
        "policy_priors": res.final_policy.priors,
        "policy_means": res.final_policy.means,
        "policy_covariances": res.final_policy.covariances,
        "snapshot_iters": res.snapshot_iters,
        "snapshot_rewards": res.snapshot_rewards,
    }


EXECUTORS = ("local", "ray")


def execute_runs(
    jobs: list[RunJob],
    workers: int,
    progress: Progress,
    *,
    executor: str = "local",
    address: str | None = None,
) -> tuple[dict[int, dict[str, np.ndarray]], dict[int, str], np.ndarray]:
    """Run whole runs as work units: in-process (one worker), a spawn process pool, or Ray.

    Returns (results by position in ``jobs``, failures by position, summed [simulation, total] seconds).
    Each run is a pure function of its job, so the results do not depend on the executor or worker count.
    """
    if executor not in EXECUTORS:
        raise ValueError(f"executor: one of {', '.join(EXECUTORS)}, got {executor!r}")
    keyed = [replace(j, key=pos) for pos, j in enumerate(jobs)]
    outcomes: list[dict[str, Any]] = []
    if executor == "ray":
        outcomes = _execute_ray(keyed, workers, progress, address)
    elif workers == 1 or len(keyed) == 1:
        global _QUEUE
        _QUEUE = progress
        try:
            for j in keyed:
                outcomes.append(run_job(j))
                progress.run_done(outcomes[-1])
        finally:
            _QUEUE = None
    else:
        ctx = mp.get_context("spawn")
        queue = ctx.Queue()  # handed to the workers as they start (no manager process to outlive a kill)
        with ProcessPoolExecutor(min(workers, len(keyed)), mp_context=ctx, initializer=_worker_init,
                                 initargs=(queue, os.getpid())) as pool:  # fmt: skip
            pending: set[Future[dict[str, Any]]] = {pool.submit(run_job, j) for j in keyed}
            while pending:
                done, pending = wait(pending, timeout=0.2, return_when=FIRST_COMPLETED)
                progress.drain(queue)
                for f in done:
                    outcomes.append(f.result())
                    progress.run_done(outcomes[-1])
        progress.drain(queue)
        queue.close()
    results: dict[int, dict[str, np.ndarray]] = {}
    failures: dict[int, str] = {}
    timing = np.zeros(2)
    for o in outcomes:
        if o["status"] == "failed":
            failures[o["key"]] = o["error"]
            continue
        timing += np.asarray(o["time_s"])
        results[o["key"]] = o["arrays"]
    return dict(sorted(results.items())), dict(sorted(failures.items())), timing


def _execute_ray(jobs: list[RunJob], workers: int, progress: Progress, address: str | None) -> list[dict[str, Any]]:
    """Whole runs as Ray tasks (one CPU each): ``address`` joins an existing cluster, else a local Ray with
    ``workers`` CPUs is started (and shut down afterwards). Run folders must be on a shared file system for
    checkpoints to survive a node; results travel back in memory."""
    try:
        import ray
    except ImportError as err:
        raise ValueError("executor 'ray' needs Ray: pip install 'stiffflop-mj[distributed]'") from err
    started = False
    if not ray.is_initialized():
        if address:
            ray.init(address=address, log_to_driver=False)
        else:
            ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False)
        started = True
    try:
        remote = ray.remote(num_cpus=1)(run_job)
        pending = [remote.remote(j) for j in jobs]
        outcomes = []
        while pending:
            done, pending = ray.wait(pending, num_returns=1, timeout=0.5)
            for ref in done:
                outcomes.append(ray.get(ref))
                progress.run_done(outcomes[-1])
        return outcomes
    finally:
        if started:
            ray.shutdown()


class Progress:
    """A one-line progress bar on stderr: runs and trials done, current mean return over runs."""

    def __init__(self, n_runs: int, trials_per_run: int, *, label: str, enabled: bool = True) -> None:
        self.n_runs, self.per_run, self.label = n_runs, trials_per_run, label
        self.enabled = enabled and sys.stderr.isatty() or enabled and os.environ.get("STIFFFLOP_PROGRESS") == "1"
        self.iters: dict[int, int] = {}
        self.last: dict[int, float] = {}
        self.done = 0
        self.t0 = time.perf_counter()
        self._last_print = 0.0

    def put(self, item: tuple[int, int, float]) -> None:  # the in-process "queue"
        run, it, ret = item
        self.iters[run] = it
        self.last[run] = ret
        self._render()

    def drain(self, queue: Any) -> None:
        while True:
            try:
                item = queue.get_nowait()
            except Exception:  # noqa: BLE001 - queue.Empty
                break
            self.put(item)

    def run_done(self, outcome: dict[str, Any]) -> None:
        self.done += 1
        self.iters[outcome["key"]] = self.per_run
        if not self.enabled:
            status = outcome["status"]
            print(f"[{self.label}] run {outcome['key']} {status} ({self.done}/{self.n_runs})", file=sys.stderr)
        self._render(force=True)

    def _render(self, force: bool = False) -> None:
        if not self.enabled:
            return
        now = time.perf_counter()
        if not force and now - self._last_print < 0.2:
            return
        self._last_print = now
        total = self.n_runs * self.per_run
        done = sum(self.iters.values())
        frac = done / max(total, 1)
        bar = "#" * int(30 * frac) + "-" * (30 - int(30 * frac))
        mean = np.mean(list(self.last.values())) if self.last else float("nan")
        elapsed = now - self.t0
        eta = elapsed / frac - elapsed if frac > 0 else float("nan")
        sys.stderr.write(
            f"\r[{self.label}] {bar} runs {self.done}/{self.n_runs}  trials {done}/{total}  "
            f"mean return {mean:7.2f}  {elapsed:5.0f}s elapsed, ~{eta:4.0f}s left "
        )
        sys.stderr.flush()

    def close(self) -> None:
        if self.enabled:
            sys.stderr.write("\n")


# --------------------------------------------------------------------------------------------------
# Summary and files
# --------------------------------------------------------------------------------------------------
def summarize(
    settings: ExperimentSettings,
    task: Task,
    prepared: Prepared,
    initial: Evaluation,
    results: dict[int, dict[str, np.ndarray]],
    failures: dict[int, str],
    timing: np.ndarray,
    wall_s: float,
) -> dict[str, Any]:
    arm = prepared.arm
    ok = list(results.values())
    final_ret = np.array([float(r["final_return"]) for r in ok])
    via = np.array([r["final_via_m"] for r in ok]).reshape(len(ok), len(task.via_points_m))
    irr = np.array([r["final_irrelevant_m"] for r in ok]).reshape(len(ok), len(task.irrelevant_m))
    viol = np.array([int(r["final_violation_steps"]) for r in ok])
    success = np.all(via <= 0.02 * arm.length_m, axis=1) & (viol == 0) if ok else np.zeros(0, bool)
    n_runs = len(ok) + len(failures)  # a diverged run has no final policy: it counts as not successful
    n_success = int(np.sum(success))
    mask_irr = prepared.mask[:, len(task.via_points_m) : len(task.via_points_m) + len(task.irrelevant_m)]
    sim_s, total_s = (float(x) for x in timing)

    def mean(a: np.ndarray, axis: int | None = 0) -> Any:
        return np.mean(a, axis=axis).tolist() if len(a) else None

    return {
        "experiment": settings.experiment,
        "backend": settings.backend,
        "runs": settings.runs,
        "iterations": settings.iterations,
        "seed": settings.seed,
        "wall_time_s": wall_s,
        "arm_length_m": arm.length_m,
        "task": task.to_dict(),
        "candidates": prepared.names,
        "mask": {
            "n_components": prepared.mask_gmm.n_components,
            "max": prepared.mask.max(axis=0).tolist(),
            "irrelevant_max": float(mask_irr.max()) if mask_irr.size else None,
        },
        "policy": {"n_components": prepared.policy0.n_components, "n_params": prepared.policy0.n_params},
        "demo": {
            "return": initial.ret,
            "via_point_distance_m": initial.via_point_distance_m.tolist(),
            "irrelevant_distance_m": initial.irrelevant_distance_m.tolist(),
            "violation_steps": initial.violation_steps,
            "retarget_error_m_max": float(prepared.retarget_error_m.max()),
        },
        "final": {
            "return_mean": mean(final_ret, None),
            "return_std": float(np.std(final_ret)) if len(ok) else None,
            "via_point_distance_m_mean": mean(via),
            "via_point_distance_m_max": via.max(axis=0).tolist() if len(ok) else None,
            "irrelevant_distance_m_mean": mean(irr),
            "violation_steps_mean": mean(viol, None),
            "success_rate": n_success / n_runs if n_runs else 0.0,
            "success_runs": n_success,
            "success_rate_ci95": success_interval(n_success, n_runs),
            "return_ratio_to_demo_min": float(final_ret.min() / initial.ret) if len(ok) and initial.ret > 0 else None,
            "runs_better_than_demo": int(np.sum(final_ret > initial.ret)),
        },
        "failed_runs": {str(k): v for k, v in failures.items()},
        "time": {
            "simulation_s": sim_s,
            "learning_s": max(total_s - sim_s, 0.0),
            "simulation_share": sim_s / total_s if total_s > 0 else None,
        },
    }


def success_interval(successes: int, runs: int, confidence: float = 0.95) -> list[float] | None:
    """Wilson score interval [low, high] of a success rate of ``successes`` out of ``runs`` (None without
    runs): with 30 runs a rate of 0.9 is known to about +-0.1, which is what a change must beat."""
    if runs == 0:
        return None
    from scipy.stats import binomtest

    ci = binomtest(successes, runs).proportion_ci(confidence_level=confidence, method="wilson")
    return [float(ci.low), float(ci.high)]


def _success_text(summary: dict[str, Any]) -> str:
    """The success rate with its count and interval, "0.83 (25/30, 95% CI 0.66-0.93)"; the bare rate for
    a summary written before those keys."""
    final = summary["final"]
    text = f"{final['success_rate']:.2f}"
    ci = final.get("success_rate_ci95")
    if ci is None or "success_runs" not in final:
        return text
    return f"{text} ({final['success_runs']}/{summary['runs']}, 95% CI {ci[0]:.2f}-{ci[1]:.2f})"


def collaborative_figures(results: dict[int, dict[str, np.ndarray]], tip_m: np.ndarray) -> dict[str, Any]:
    """Mid-point experiment extras: how far the measured tip strayed from the surgeon's command, and the
    distance of the measured backbone from the trocar port (the base point, held during the cut)."""
    if not results:
        return {"tip_tracking_error_m": {"mean": None, "max": None}, "trocar_error_m_max": None}
    tip_err = np.stack([np.linalg.norm(r["final_body"][:, -1, :] - tip_m, axis=-1) for r in results.values()])
    out: dict[str, Any] = {"tip_tracking_error_m": {"mean": float(tip_err.mean()), "max": float(tip_err.max())}}
    if all("final_trocar_error_m" in r for r in results.values()):  # measured in the scene
        out["trocar_error_m_max"] = max(float(r["final_trocar_error_m"]) for r in results.values())
        names = [str(k) for k in next(iter(results.values()))["final_contact_organs"]]
        forces = np.stack([r["final_contact_n"] for r in results.values()])
        out["organ_contact_n_max"] = {k: float(v) for k, v in zip(names, forces.max(axis=0), strict=True)}
    else:  # the arm alone: the backbone's base point, the base frame's origin
        out["trocar_error_m_max"] = max(float(np.linalg.norm(r["final_body"][:, 0, :], axis=-1).max())
                                        for r in results.values())  # fmt: skip
    return out


def one_line_summary(summary: dict[str, Any]) -> str:
    if "variants" in summary:
        parts = [f"{k}: success {_success_text(v)}" for k, v in summary["variants"].items()]
        return (
            f"{summary['experiment']} ({summary['backend']}): "
            + ", ".join(parts)
            + (f" | {summary['wall_time_s']:.0f}s")
        )
    f, d = summary["final"], summary["demo"]
    via = ", ".join(f"{x * 1e3:.1f}" for x in (f["via_point_distance_m_mean"] or []))
    demo_via = ", ".join(f"{x * 1e3:.1f}" for x in d["via_point_distance_m"])
    ret = f["return_mean"] if f["return_mean"] is not None else math.nan
    viol = f["violation_steps_mean"] if f["violation_steps_mean"] is not None else math.nan  # every run failed
    return (
        f"{summary['experiment']} ({summary['backend']}, {summary['runs']} x {summary['iterations']}): "
        f"return {d['return']:.2f} -> {ret:.2f}, via distance [{demo_via}] -> [{via}] mm, "
        f"violations {viol:.2f}, success {_success_text(summary)}, "
        f"{len(summary['failed_runs'])} failed, {summary['wall_time_s']:.0f}s"
        + _collaborative_line(summary)
    )


def _collaborative_line(summary: dict[str, Any]) -> str:
    tip = summary.get("tip_tracking_error_m")
    if not tip or tip["max"] is None:
        return ""
    line = f"; tip tracking mean {tip['mean'] * 1e3:.2f} / max {tip['max'] * 1e3:.2f} mm"
    if summary.get("trocar_error_m_max") is not None:
        line += f", trocar {summary['trocar_error_m_max'] * 1e3:.2f} mm"
    if summary.get("organ_contact_n_max"):
        line += ", organ contact max " + ", ".join(
            f"{k.removeprefix('organ_')} {v:.2f} N" for k, v in summary["organ_contact_n_max"].items())
    return line


def write_outputs(
    settings: ExperimentSettings,
    name: str,
    task: Task,
    prepared: Prepared,
    initial: Evaluation,
    q_init: np.ndarray,
    body_init: np.ndarray,
    results: dict[int, dict[str, np.ndarray]],
    failures: dict[int, str],
    out: Path,
    *,
    planner: Any = None,
) -> list[str]:
    """returns.csv, arrays.npz, figures and the video; returns the written figure names. ``planner``
    (mid-point control) turns a policy output into q(t) for the video."""
    runs = sorted(results)
    with open(out / "returns.csv", "w") as f:
        f.write("run,iteration,return\n")
        for i in runs:
            for it, r in enumerate(results[i]["returns"]):
                f.write(f"{i},{it},{float(r)!r}\n")
    arrays: dict[str, Any] = {
        "times_s": prepared.times_s,
        "mask": prepared.mask,
        "demo_path": prepared.demo_path_m,
        "demo_rewards": prepared.demo_rewards,
        "initial_q": q_init,
        "initial_body": body_init,
        "initial_rewards": initial.rewards,
        "runs": np.array(runs, dtype=int),
    }
    if runs:
        for key in ("returns", "final_q", "final_body", "final_rewards", "final_theta", "snapshot_iters",
                    "snapshot_rewards"):  # fmt: skip
            arrays[key] = np.stack([results[i][key] for i in runs])
    np.savez_compressed(out / "arrays.npz", **arrays)
    from stiffflop_mj.viz import plots

    rconf = settings.refinement()
    point_index = -1 if rconf.point_s is None else int(round(rconf.point_s * rconf.n_per_link))
    tip_command = None if planner is None else planner.tip_m
    figures = plots.experiment_figures(task, prepared, initial, q_init, body_init, results, out,
                                       point_index=point_index, tip_command=tip_command)  # fmt: skip
    if settings.video and runs:
        best = max(runs, key=lambda i: float(results[i]["final_return"]))
        try:
            q_best = results[best]["final_q"]
            if planner is not None:
                q_best = planner.plan(q_best)
            # what the arm was commanded: the physics arm holds only what its chambers can
            q_best = _shared_backend(settings.backend, prepared.arm, task.duration_s, rconf.n_per_link).project(q_best)
            write_video(settings, task, q_best, out / "video.mp4", tip_command)
            figures.append("video.mp4")
        except Exception as err:  # noqa: BLE001 - a missing GL backend must not lose the results
            print(f"warning: video not written ({err})", file=sys.stderr)
    return figures


def write_video(settings: ExperimentSettings, task: Task, q: np.ndarray, path: Path,
                tip_command: np.ndarray | None = None) -> None:
    """The video of a motion with the task drawn in: via-points, irrelevant candidates, the sphere and
    (mid-point experiment) the surgeon's cut path at the tip; in the scene the experiment ran in (its
    organs, the base at the cannula's inner mouth), else in the empty cavity."""
    from stiffflop_mj.physics.arm_model import ArmParams
    from stiffflop_mj.viz.render import render_trajectory, task_markers

    params = ArmParams(n_segments=settings.n_links, rest_length_m=settings.rest_length_m)
    scene = settings.scene_params(task)
    insertion = None if scene is None else 0.5 * scene.trocar_length_m
    render_trajectory(q, params, path, fps=25, duration_s=task.duration_s, camera="overview", width=480,
                      height=360, markers=task_markers(task, path_m=tip_command), scene_params=scene,
                      insertion_m=insertion)  # fmt: skip
