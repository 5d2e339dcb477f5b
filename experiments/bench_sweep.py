"""Sweep throughput: runs per minute with 1 and 2 local workers and through a local Ray with 2 CPUs.

Run: MUJOCO_GL=egl .venv/bin/python experiments/bench_sweep.py [--runs 3] [--iterations 40] [--backend physics]
The same grid (K = 2 and 3 on the tip task) is run by each executor; the results must be identical.
Setup (demonstration, mask, retargeting) and Ray's start-up are timed separately from the runs; the
process pool's start-up is inside (it is paid per sweep).
"""

from __future__ import annotations

import argparse
import importlib.util
import tempfile
import time
from pathlib import Path

from stiffflop_mj.experiments.executors import execute_runs
from stiffflop_mj.experiments.plan import plan_experiment
from stiffflop_mj.experiments.progress import RunProgress
from stiffflop_mj.experiments.sweep import sweep_cells
from stiffflop_mj.transfer.demonstration import write_demo_csv
from stiffflop_mj.transfer.demonstrator import record_demonstration
from stiffflop_mj.transfer.task import default_task_path, load_task


def measure(cells, out: Path, workers: int, executor: str) -> tuple[float, float, list]:
    t0 = time.perf_counter()
    plans = [plan_experiment(s, out / name, overwrite=True) for name, s in cells]
    jobs = [j for p in plans for sub in p.subs for j in sub.jobs]
    t_setup = time.perf_counter() - t0
    t1 = time.perf_counter()
    outcomes = execute_runs(jobs, workers, RunProgress(len(jobs), 1, label="bench", enabled=False), executor=executor)
    t_runs = time.perf_counter() - t1
    returns = [o.record.returns.tolist() for o in outcomes if o.record is not None]
    return t_setup, t_runs, returns


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--runs", type=int, default=3, help="runs per cell")
    parser.add_argument("--iterations", type=int, default=40)
    parser.add_argument("--backend", default="physics")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        demo = Path(tmp) / "demo.csv"
        write_demo_csv(record_demonstration(load_task(default_task_path("tip")), seed=0).demonstration, demo)
        configs = [("local", 1), ("local", 2)]
        if importlib.util.find_spec("ray") is not None:
            configs.append(("ray", 2))
        figures, reference = {}, None
        for executor, workers in configs:
            cells = sweep_cells("tip", n_links=[2, 3], task_paths=[default_task_path("tip")], seeds=[0],
                                runs=args.runs, iterations=args.iterations, backend=args.backend,
                                workers=workers, demo_path=demo)  # fmt: skip
            if executor == "ray":  # start Ray before the clock: its start-up is paid once per cluster
                import ray

                ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False)
            t_setup, t_runs, returns = measure(cells, Path(tmp) / f"{executor}{workers}", workers, executor)
            n = len(returns)
            figures[(executor, workers)] = 60 * n / t_runs
            same = reference is None or returns == reference
            reference = reference or returns
            print(
                f"{executor:>5} x {workers}: {n} runs of {args.iterations} trials in {t_runs:6.1f} s "
                f"({figures[(executor, workers)]:6.1f} runs/min; setup {t_setup:.1f} s), identical: {same}"
            )
        print(f"2 local workers / 1 worker: {figures[('local', 2)] / figures[('local', 1)]:.2f}x (target >= 1.7x)")
        if ("ray", 2) in figures:
            print(f"Ray (2 CPUs) / 1 local worker: {figures[('ray', 2)] / figures[('local', 1)]:.2f}x")


if __name__ == "__main__":
    main()
