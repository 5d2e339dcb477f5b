"""`stiffflop sweep`: a grid of experiments (arm segments x tasks x seeds), run as one pool of runs.

Every option of ``stiffflop experiment`` (the same table, the same defaults) applies to every cell; the
grid axes take several values each (repeats are merged).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from stiffflop_mj.cli.experiment import (
    RUN_OPTIONS,
    SETTING_OPTIONS,
    HelpFormatter,
    add_options,
    check_executor,
    setting_values,
)
from stiffflop_mj.experiments.outputs import check_writable
from stiffflop_mj.experiments.registry import EXPERIMENTS
from stiffflop_mj.experiments.sweep import execute_sweep, sweep_cells

__all__ = ["add_arguments", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.formatter_class = HelpFormatter
    parser.add_argument("--experiment", default="tip", choices=sorted(EXPERIMENTS), help="experiment of every cell")
    parser.add_argument("--n-links", type=int, nargs="+", default=[3], help="numbers of segments to grid over")
    parser.add_argument("--task", type=Path, nargs="+", help="task files to grid over (default: the experiment's)")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0], help="master seeds to grid over")
    parser.add_argument("--out", type=Path, default=Path("out/sweep"), help="output folder")
    add_options(parser, SETTING_OPTIONS + RUN_OPTIONS)


def run(args: argparse.Namespace) -> int:
    cells = sweep_cells(args.experiment, n_links=args.n_links, task_paths=args.task or [], seeds=args.seeds,
                        **setting_values(args))  # fmt: skip
    settings = cells[0][1]
    check_writable(args.out)  # before any work; the library checks what the folder holds
    check_executor(args)
    t0 = time.perf_counter()
    rows = execute_sweep(cells, args.out, workers=int(settings.workers or 1), executor=args.executor,
                         address=args.address, resume=args.resume, overwrite=args.overwrite,
                         progress=settings.progress)  # fmt: skip
    wall = time.perf_counter() - t0
    n_runs = sum(r["runs"] for r in rows)
    print(f"sweep: {len(rows)} cells, {n_runs} runs in {wall:.0f}s ({60 * n_runs / wall:.1f} runs/min) "
          f"-> {args.out / 'sweep.csv'}")  # fmt: skip
    for r in rows:
        ratio = "n/a" if r["return_mean"] is None else f"x{r['return_mean'] / r['demo_return']:.3f}"
        print(f"  {r['cell']:<28} success {r['success_rate']:.2f}  return {ratio}")
    return 0
