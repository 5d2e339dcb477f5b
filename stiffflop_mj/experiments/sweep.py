"""`stiffflop sweep`: a grid of experiments (arm designs x task geometries x seeds), run as one pool of runs.

Each cell is a full experiment in its own folder (``<out>/<cell>/``: config, runs, summary, figures). The
work units are whole runs of all cells together, dispatched to the local process pool or to Ray, so a
slow cell does not hold back the others; the results are identical whatever the executor and the
worker count. ``sweep.csv`` has one row per cell and ``sweep.png`` compares the cells.

Varying ``--n-links`` transfers the same demonstration to arms with different numbers of segments (the
paper's "one-to-many" transfer): the demonstration is rescaled to each arm's length and retargeted by
that arm's IK.
"""

from __future__ import annotations

import argparse
import csv
import itertools
import os
import time
from pathlib import Path
from typing import Any

import numpy as np

from stiffflop_mj.experiments.runner import (
    EXECUTORS,
    EXPERIMENTS,
    ExperimentSettings,
    Plan,
    Progress,
    _write_json,
    execute_runs,
    finish_experiment,
    finish_sub_experiment,
    plan_experiment,
)
from stiffflop_mj.transfer.backends import BACKENDS
from stiffflop_mj.transfer.task import default_task_path

__all__ = ["Cell", "execute_sweep", "sweep_cells"]

Cell = tuple[str, ExperimentSettings]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--experiment", default="tip", choices=sorted(EXPERIMENTS), help="experiment of every cell")
    parser.add_argument("--n-links", type=int, nargs="+", default=[3], help="numbers of segments to grid over")
    parser.add_argument("--task", type=Path, nargs="+", help="task files to grid over (default: the experiment's)")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0], help="master seeds to grid over")
    parser.add_argument("--runs", type=int, default=4, help="runs per cell (default 4)")
    parser.add_argument("--iterations", type=int, default=100, help="trials per run (default 100)")
    parser.add_argument("--backend", choices=BACKENDS, default="kinematic",
                        help="kinematic (default), pneumatic or physics")
    parser.add_argument("--workers", type=int, default=None, help="parallel runs (default: all cores)")
    parser.add_argument("--executor", choices=EXECUTORS, default="local", help="local process pool or Ray")
    parser.add_argument("--address", help="Ray cluster address (default: start a local Ray)")
    parser.add_argument("--demo", type=Path, help="demonstration CSV for every cell")
    parser.add_argument("--out", type=Path, default=Path("out/sweep"), help="output folder")
    parser.add_argument("--resume", action="store_true", help="skip finished cells and runs")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing sweep in --out")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def sweep_cells(
    experiment: str,
    *,
    n_links: list[int],
    task_paths: list[Path],
    seeds: list[int],
    runs: int,
    iterations: int,
    backend: str,
    workers: int,
    demo_path: Path | None = None,
    progress: bool = False,
) -> list[Cell]:
    """The grid: one ExperimentSettings per (n_links, task, seed), named ``K{k}_{task}_s{seed}``."""
    if not n_links or not task_paths or not seeds:
        raise ValueError("sweep: give at least one value for --n-links, --task and --seeds")
    if any(k < 1 for k in n_links):
        raise ValueError(f"--n-links: every value must be >= 1, got {n_links}")
    if any(s < 0 for s in seeds):
        raise ValueError(f"--seeds: every value must be >= 0, got {seeds}")
    stems = [p.stem for p in task_paths]
    if len(set(stems)) != len(stems):
        raise ValueError("--task: two task files share a name; give them distinct file names")
    spec = EXPERIMENTS[experiment]
    cells = []
    for k, path, seed in itertools.product(n_links, task_paths, seeds):
        settings = ExperimentSettings(
            experiment=experiment,
            backend=backend,
            runs=runs,
            iterations=iterations,
            seed=seed,
            workers=workers,
            n_links=k,
            task_paths=(str(path),),
            demo_path=None if demo_path is None else str(demo_path),
            point=spec.point,
            video=False,
            progress=progress,
            scene=spec.point == "midpoint",
        )
        cells.append((f"K{k}_{path.stem}_s{seed}", settings))
    return cells


def execute_sweep(
    cells: list[Cell],
    out: Path,
    *,
    workers: int,
    executor: str = "local",
    address: str | None = None,
    resume: bool = False,
    overwrite: bool = False,
    progress: bool = False,
) -> list[dict[str, Any]]:
    """Plan every cell, run all their runs as one pool, finish each cell; write sweep.csv and sweep.png."""
    t0 = time.perf_counter()
    out.mkdir(parents=True, exist_ok=True)
    plans: list[tuple[str, Plan]] = []
    for name, settings in cells:
        cell_out = out / name
        done = resume and (cell_out / "summary.json").exists()
        try:
            plan = plan_experiment(settings, cell_out, resume=resume or done, overwrite=overwrite and not done)
        except ValueError as err:
            raise ValueError(f"sweep cell {name}: {err}") from None
        plans.append((name, plan))
    jobs, owners = [], []
    for c, (_, plan) in enumerate(plans):
        for s, sub in enumerate(plan.subs):
            for job in sub.jobs:
                jobs.append(job)
                owners.append((c, s, job.index))
    iterations = cells[0][1].iterations if cells else 0
    bar = Progress(len(jobs), iterations + 1, label="sweep", enabled=progress)
    results, failures, _ = execute_runs(jobs, workers, bar, executor=executor, address=address)
    bar.close()
    rows = []
    for c, (name, plan) in enumerate(plans):
        summaries = {}
        for s, sub in enumerate(plan.subs):
            mine = [pos for pos, o in enumerate(owners) if o[:2] == (c, s)]
            res = {owners[p][2]: results[p] for p in mine if p in results}
            fail = {owners[p][2]: failures[p] for p in mine if p in failures}
            cell_time = sum((np.asarray(r["time_s"]) for r in res.values()), np.zeros(2))
            summaries[sub.name] = finish_sub_experiment(plan.settings, sub, res, fail, cell_time, float(cell_time[1]))
        summary = finish_experiment(plan, summaries)
        rows.append(_row(name, plan.settings, summary))
    _write_csv(out / "sweep.csv", rows)
    _plot(rows, out / "sweep.png")
    _write_json(out / "sweep.json", {"cells": rows, "wall_time_s": time.perf_counter() - t0,
                                      "executor": executor, "workers": workers})  # fmt: skip
    return rows


def _row(name: str, settings: ExperimentSettings, summary: dict[str, Any]) -> dict[str, Any]:
    f, d = summary["final"], summary["demo"]
    via = f["via_point_distance_m_mean"] or []
    return {
        "cell": name,
        "experiment": settings.experiment,
        "n_links": settings.n_links,
        "task": Path(settings.task_paths[0]).stem,
        "seed": settings.seed,
        "backend": settings.backend,
        "runs": settings.runs,
        "iterations": settings.iterations,
        "arm_length_m": summary["arm_length_m"],
        "demo_return": d["return"],
        "return_mean": f["return_mean"],
        "return_std": f["return_std"],
        "via_point_distance_m_mean": float(np.mean(via)) if via else None,
        "via_point_distance_m_max": float(np.max(f["via_point_distance_m_max"])) if via else None,
        "violation_steps_mean": f["violation_steps_mean"],
        "success_rate": f["success_rate"],
        "failed_runs": len(summary["failed_runs"]),
    }


def _write_csv(path: Path, rows: list[dict[str, Any]]) -> None:
    tmp = path.with_suffix(".tmp")
    with open(tmp, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]) if rows else ["cell"])
        writer.writeheader()
        writer.writerows(rows)
    os.replace(tmp, path)


def _plot(rows: list[dict[str, Any]], path: Path) -> None:
    if not rows:
        return
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [r["cell"] for r in rows]
    x = np.arange(len(rows))
    fig, axes = plt.subplots(1, 3, figsize=(max(8, 1.2 * len(rows) + 4), 3.6))
    axes[0].bar(x, [r["return_mean"] / r["demo_return"] for r in rows], color="0.4")
    axes[0].axhline(1.0, color="tab:blue", ls=":")
    axes[0].set_ylabel("final / initial return")
    axes[1].bar(x, [1e3 * (r["via_point_distance_m_mean"] or np.nan) for r in rows], color="tab:red")
    axes[1].set_ylabel("via-point distance, mean [mm]")
    axes[2].bar(x, [r["success_rate"] for r in rows], color="tab:green")
    axes[2].set_ylim(0, 1.05)
    axes[2].set_ylabel("success rate")
    for ax in axes:
        ax.set_xticks(x, names, rotation=45, ha="right", fontsize=7)
    fig.suptitle("sweep: one demonstration, many embodiments and tasks")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def run(args: argparse.Namespace) -> int:
    workers = args.workers if args.workers is not None else (os.cpu_count() or 1)
    if workers < 1:
        raise ValueError(f"--workers: must be >= 1, got {workers}")
    if args.runs < 1 or args.iterations < 0:
        raise ValueError("--runs must be >= 1 and --iterations >= 0")
    spec = EXPERIMENTS[args.experiment]
    tasks = args.task or [default_task_path(t) for t in spec.tasks]
    cells = sweep_cells(
        args.experiment,
        n_links=args.n_links,
        task_paths=[Path(t) for t in tasks],
        seeds=args.seeds,
        runs=args.runs,
        iterations=args.iterations,
        backend=args.backend,
        workers=workers,
        demo_path=args.demo,
    )
    t0 = time.perf_counter()
    rows = execute_sweep(cells, args.out, workers=workers, executor=args.executor, address=args.address,
                     resume=args.resume, overwrite=args.overwrite, progress=not args.no_progress)  # fmt: skip
    wall = time.perf_counter() - t0
    n_runs = sum(r["runs"] for r in rows)
    print(f"sweep: {len(rows)} cells, {n_runs} runs in {wall:.0f}s ({60 * n_runs / wall:.1f} runs/min) "
          f"-> {args.out / 'sweep.csv'}")  # fmt: skip
    for r in rows:
        print(f"  {r['cell']:<28} success {r['success_rate']:.2f}  return x{r['return_mean'] / r['demo_return']:.3f}")
    return 0
