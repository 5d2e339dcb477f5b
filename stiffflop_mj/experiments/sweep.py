"""Sweeps: a grid of experiments (arm designs x task geometries x seeds), run as one pool of runs.

Each cell is a full experiment in its own folder (``<out>/<cell>/``: config, runs, summary, figures). The
work units are whole runs of all cells together, dispatched to the local process pool or to Ray, so a
slow cell does not hold back the others; the results are identical whatever the executor and the
worker count. ``sweep.csv`` has one row per cell and ``sweep.png`` compares the cells. Every cell is
validated and planned before the first folder is created, so a refused sweep leaves nothing behind.

Varying ``n_links`` transfers the same demonstration to arms with different numbers of segments (the
paper's "one-to-many" transfer): the demonstration is rescaled to each arm's length and retargeted by
that arm's IK.
"""

from __future__ import annotations

import csv
import itertools
import json
import os
import shutil
import time
from pathlib import Path
from typing import Any

import numpy as np

from stiffflop_mj.experiments.executors import execute_runs
from stiffflop_mj.experiments.outputs import check_out, check_writable, open_out, write_json
from stiffflop_mj.experiments.plan import RERUN_KEYS, Plan, config_dict, open_plan, plan_experiment
from stiffflop_mj.experiments.progress import RunProgress
from stiffflop_mj.experiments.registry import EXPERIMENTS
from stiffflop_mj.experiments.results import RunOutcome, RunSet
from stiffflop_mj.experiments.runner import finish_experiment, finish_sub_experiment, print_warnings
from stiffflop_mj.experiments.settings import ExperimentSettings, build_settings
from stiffflop_mj.transfer.task import default_task_path

__all__ = ["SWEEP_FILES", "Cell", "execute_sweep", "sweep_cells"]

Cell = tuple[str, ExperimentSettings]
SWEEP_FILES = ("sweep.csv", "sweep.png", "sweep.json")


def _unique(values: list[Any]) -> list[Any]:
    return list(dict.fromkeys(values))


def sweep_cells(experiment: str, *, n_links: list[int], task_paths: list[Path | str], seeds: list[int],
                **options: Any) -> list[Cell]:  # fmt: skip
    """The grid, one validated ExperimentSettings per (n_links, task, seed), named ``K{k}_{task}_s{seed}``;
    repeated values are merged. ``options`` are the other settings (as ``settings.build_settings`` takes
    them), the same for every cell; without a video by default."""
    n_links, seeds = _unique(list(n_links)), _unique(list(seeds))
    if experiment not in EXPERIMENTS:
        raise ValueError(f"--experiment: one of {', '.join(sorted(EXPERIMENTS))}, got {experiment!r}")
    if not task_paths:  # the experiment's own task files
        task_paths = [default_task_path(t) for t in EXPERIMENTS[experiment].tasks]
    paths = _unique([str(Path(p)) for p in task_paths])
    if not n_links or not paths or not seeds:
        raise ValueError("sweep: give at least one value for --n-links, --task and --seeds")
    stems = [Path(p).stem for p in paths]
    if len(set(stems)) != len(stems):
        raise ValueError("--task: two task files share a name; give them distinct file names")
    options = {"video": False, **options}
    cells = []
    for k, path, seed in itertools.product(n_links, paths, seeds):
        name = f"K{k}_{Path(path).stem}_s{seed}"
        try:
            settings = build_settings(experiment, n_links=k, task_paths=(path,), seed=seed, **options)
        except ValueError as err:
            raise ValueError(f"sweep cell {name}: {err}") from None
        cells.append((name, settings))
    return cells


def _check_root(out: Path, cells: list[Cell], *, overwrite: bool) -> bool:
    """Whether the sweep folder must be emptied: it holds something other than this sweep's cells and files
    (refused without ``overwrite``)."""
    check_writable(out)
    if not out.exists():
        return False
    mine = {name for name, _ in cells} | set(SWEEP_FILES)
    foreign = sorted(p.name for p in out.iterdir() if p.name not in mine)
    if foreign and not overwrite:
        raise ValueError(f"--out {out}: holds {', '.join(foreign[:3])}{' ...' if len(foreign) > 3 else ''}, which "
                         "is not part of this sweep; give another --out, or --overwrite to delete it")  # fmt: skip
    return bool(foreign)


def _plans(cells: list[Cell], out: Path, *, resume: bool, overwrite: bool) -> list[Plan | None]:
    """Each cell's plan; None for a finished cell of this configuration kept by ``resume``."""
    plans: list[Plan | None] = []
    for name, settings in cells:
        cell_out = out / name
        try:
            if resume and (cell_out / "summary.json").exists():
                check_out(cell_out, config_dict(settings), RERUN_KEYS, resume=True, overwrite=False)
                plans.append(None)
                continue
            plans.append(plan_experiment(settings, cell_out, resume=resume, overwrite=overwrite))
        except ValueError as err:
            raise ValueError(f"sweep cell {name}: {err}") from None
    return plans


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
    """Plan every cell, run all their runs as one pool, finish each cell; write sweep.csv, sweep.png and
    sweep.json. Returns one row per cell."""
    t0 = time.perf_counter()
    empty_root = _check_root(out, cells, overwrite=overwrite)
    plans = _plans(cells, out, resume=resume, overwrite=overwrite)
    if empty_root:
        shutil.rmtree(out)
    open_out(out, "new")
    jobs, owners = [], []
    for c, plan in enumerate(plans):
        if plan is None:
            continue
        open_plan(plan)
        for s, sub in enumerate(plan.subs):
            print_warnings(f"{cells[c][0]}/{sub.name}", sub.warnings)
            jobs.extend(sub.jobs)
            owners.extend((c, s, job.index) for job in sub.jobs)
    iterations = max((int(settings.iterations or 0) for _, settings in cells), default=0)
    bar = RunProgress(len(jobs), iterations + 1, label="sweep", enabled=progress)
    try:
        outcomes = execute_runs(jobs, workers, bar, executor=executor, address=address)
    finally:
        bar.close()
    rows = []
    for c, ((name, settings), plan) in enumerate(zip(cells, plans, strict=True)):
        if plan is None:  # finished before: its summary as written
            rows.append(_row(name, settings, json.loads((out / name / "summary.json").read_text())))
        else:
            rows.append(_finish_cell(name, plan, c, outcomes, owners))
    _write_csv(out / "sweep.csv", rows)
    _plot(rows, out / "sweep.png")
    write_json(out / "sweep.json", {"cells": rows, "wall_time_s": time.perf_counter() - t0,
                                     "executor": executor, "workers": workers})  # fmt: skip
    return rows


def _finish_cell(name: str, plan: Plan, c: int, outcomes: list[RunOutcome],
                 owners: list[tuple[int, int, int]]) -> dict[str, Any]:  # fmt: skip
    summaries = {}
    for s, sub in enumerate(plan.subs):
        mine = [o for o in outcomes if owners[o.key][:2] == (c, s)]
        runs = RunSet.from_outcomes(mine, {o.key: owners[o.key][2] for o in mine})
        summaries[sub.name] = finish_sub_experiment(plan.settings, sub, runs, float(runs.timing_s[1]))
    return _row(name, plan.settings, finish_experiment(plan, summaries))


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
    axes[0].bar(x, [(r["return_mean"] or np.nan) / r["demo_return"] for r in rows], color="0.4")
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
