"""Has an experiment's search finished? A local search from each run's final policy on the run's backend.

Run: .venv/bin/python experiments/local_search.py OUT_DIR [--runs failing|all|0,3,7] [--evals 300]
                                                 [--workers 2] [--seed 0]

OUT_DIR is one experiment's (or one variant's) output folder, with its ``runs/run_NNN`` checkpoints and the
``config.json`` that rebuilds the experiment (the demonstration is re-recorded from its seed, or read from
its ``--demo`` file). For each chosen run (default: the runs that fail), pycma's CMA-ES (the ``cma`` extra)
starts at the run's final policy (result.npz: the search mean or, with ``--final best``, the best trial
where it scored higher) with the run's own last exploration floor as its covariance and maximizes the
same return on the same backend for ``--evals`` trials. Per run it prints the
share of the run's last 100 trials that entered their phase's M best (the success rate that the floor's
one-fifth rule steers to 1/5; well below it, the floor sits at its lower clip), the final policy's return
and via-point distances, the best return the local search found and its via-point distances, and how many
of its trials succeed (every via-point within 2 % of the arm length, no step inside the sphere) with the
best return among them. A run whose best nearby policy succeeds had not finished its
search; a run where no nearby trial succeeds sits at a local maximum of the return that is not a success.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from multiprocessing import Pool
from pathlib import Path
from typing import Any

import numpy as np

from stiffflop_mj.experiments.checkpoints import RunIdentity, load_result
from stiffflop_mj.experiments.plan import plan_experiment
from stiffflop_mj.experiments.settings import ExperimentSettings
from stiffflop_mj.transfer.objectives import SUCCESS_TOLERANCE
from stiffflop_mj.transfer.refinement import evaluate_policy
from stiffflop_mj.transfer.task import Task

_STATE: dict[str, Any] = {}


def _config_for(out: Path) -> tuple[dict[str, Any], str]:
    """The experiment's config.json (in ``out`` or its parent) and the label of ``out``'s task."""
    for path in (out / "config.json", out.parent / "config.json"):
        if path.exists():
            config = json.loads(path.read_text())
            tasks = config["tasks"]
            return config, out.name if out.name in tasks else next(iter(tasks))
    raise ValueError(f"{out}: no config.json in the folder or above it")


def _settings(config: dict[str, Any], task_file: Path) -> ExperimentSettings:
    r = config["refinement"]
    return ExperimentSettings(
        experiment=config["experiment"], backend=config["backend"], runs=1, iterations=1, seed=config["seed"],
        workers=1, n_links=config["n_links"], credit=r["credit"], floor=r["floor"],
        floor_scale_min=r["floor_scale_min"], policy_space=r["policy_space"], floor_shape=r["floor_shape"],
        rest_length_m=config["rest_length_m"], task_paths=(str(task_file),), demo_path=config["demo_path"],
        video=False, progress=False, scene=config["scene"],
    )  # fmt: skip


def _init(config: dict[str, Any], task: dict[str, Any], label: str) -> None:
    with tempfile.TemporaryDirectory() as tmp:  # the settings read the task from a file
        task_file = Path(tmp) / f"{label}.json"
        task_file.write_text(json.dumps(task))
        sub = plan_experiment(_settings(config, task_file), Path(tmp) / "plan").subs[0]  # plans, writes nothing
    job = sub.jobs[0]
    backend = job.backend()
    _STATE.update(prepared=sub.prepared, task=sub.task, config=job.config, backend=backend,
                  planner=job.planner(backend))  # fmt: skip


def _evaluate(theta: np.ndarray) -> tuple[float, np.ndarray, bool]:
    """(return, via-point distances [mm], success) of the policy with the search parameters theta."""
    prepared, task = _STATE["prepared"], _STATE["task"]
    ev, _, _ = evaluate_policy(prepared, task, prepared.policy0.with_theta(theta), _STATE["backend"], _STATE["config"],
                               planner=_STATE["planner"])  # fmt: skip
    return float(ev.ret), 1e3 * ev.via_point_distance_m, ev.succeeded(prepared.arm.length_m)


def entered_rate(credits: np.ndarray, n_best: int, n_initial: int, last: int = 100) -> float:
    """Share of the last ``last`` trials (n, G) that entered their credit group's M best so far, mean over
    the groups: the success rate that the floor's one-fifth rule steers to 1/5."""
    n = credits.shape[0]
    start = max(n_initial, n - last)
    if start >= n:
        return float("nan")
    entered = [credits[i] > np.sort(credits[:i], axis=0)[-n_best] if i >= n_best else np.ones(credits.shape[1], bool)
               for i in range(start, n)]  # fmt: skip
    return float(np.mean(entered))


def local_search(checkpoint: Path, evals: int, seed: int) -> dict[str, Any]:
    """CMA-ES from a run's final policy with its last exploration floor; the figures printed per run."""
    from stiffflop_mj.learning.cmaes import CMAES

    with np.load(checkpoint) as c:
        start = c["opt_mean"]
        result = checkpoint.parent / "result.npz"
        if result.exists():  # the policy the run returned (RefinementConfig.final)
            with np.load(result) as r:
                start = r["final_theta"]
        scale = c["opt_floor_scales"][c["opt_groups"].astype(int)]
        floor = c["opt_min_cov"] * np.outer(scale, scale)
        rate = entered_rate(c["opt_credits"], int(c["opt_n_best"]), int(c["opt_n_initial"]))
    ret0, via0, ok0 = _evaluate(start)
    opt = CMAES(start, floor, rng=np.random.default_rng(seed))
    best = (ret0, via0, ok0)
    best_ok = ret0 if ok0 else None
    n_ok = 0
    for _ in range(evals):
        theta = opt.ask()
        ret, via, ok = _evaluate(theta)
        opt.tell(theta, ret)
        if ret > best[0]:
            best = (ret, via, ok)
        if ok:
            n_ok += 1
            best_ok = ret if best_ok is None else max(best_ok, ret)
    return {"entered_rate": rate, "return": ret0, "via_mm": via0, "ok": ok0, "best_return": best[0],
            "best_via_mm": best[1], "best_ok": best[2], "successes": n_ok, "best_success_return": best_ok}  # fmt: skip


def _job(args: tuple[Path, int, int]) -> dict[str, Any]:
    return local_search(*args)


def _chosen_runs(out: Path, spec: str, config: dict[str, Any]) -> list[Path]:
    runs = sorted(p for p in (out / "runs").glob("run_*") if (p / "checkpoint.npz").exists())
    if not runs:
        raise ValueError(f"{out / 'runs'}: no run checkpoints (give one experiment's or one variant's output folder)")
    if spec == "all":
        return runs
    if spec == "failing":
        arm_length_m = config["n_links"] * config["rest_length_m"]
        chosen = []
        for p in runs:
            if not (p / "result.npz").exists():
                continue  # a run that did not finish
            run = int(p.name.split("_")[1])
            identity = RunIdentity(run, int(config["run_seeds"][run]), config["config_hash"])
            if not load_result(p / "result.npz", identity).final.succeeded(arm_length_m):
                chosen.append(p)
        return chosen
    try:
        wanted = [int(x) for x in spec.split(",")]
    except ValueError:
        raise ValueError(f"--runs: 'failing', 'all' or run numbers like 0,3,7, got {spec!r}") from None
    by_number = {int(p.name.split("_")[1]): p for p in runs}
    missing = [w for w in wanted if w not in by_number]
    if missing:
        raise ValueError(f"--runs: no checkpoint for run(s) {missing} in {out / 'runs'}")
    return [by_number[w] for w in wanted]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", type=Path, help="an experiment's (or one variant's) output folder")
    parser.add_argument("--runs", default="failing", help="failing (default), all, or run numbers: 0,3,7")
    parser.add_argument("--evals", type=int, default=300, help="trials of the local search per run (default 300)")
    parser.add_argument("--workers", type=int, default=2, help="processes (default 2)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the local searches (default 0)")
    args = parser.parse_args(argv)
    if args.evals < 1 or args.workers < 1 or args.seed < 0:
        parser.error("--evals and --workers must be >= 1 and --seed >= 0")
    try:
        import cma  # noqa: F401
    except ImportError:
        parser.error("the local search needs the optional 'cma' package: pip install 'stiffflop-mj[cma]'")
    try:
        config, label = _config_for(args.out)
        task = Task.from_dict(config["tasks"][label])
        tolerance_m = SUCCESS_TOLERANCE * config["n_links"] * config["rest_length_m"]
        runs = _chosen_runs(args.out, args.runs, config)
    except (ValueError, KeyError, OSError, json.JSONDecodeError) as exc:
        parser.error(str(exc))
    print(f"{label} ({config['backend']}): local search of {args.evals} trials from the final policy of "
          f"{len(runs)} run(s), tolerance {1e3 * tolerance_m:.1f} mm")  # fmt: skip
    if not runs:
        return 0
    jobs = [(p / "checkpoint.npz", args.evals, args.seed) for p in runs]
    rows = []
    init_args = (config, task.to_dict(), label)
    workers = min(args.workers, len(jobs))
    pool = Pool(workers, initializer=_init, initargs=init_args) if workers > 1 else None
    if pool is None:
        _init(*init_args)
    try:
        results = pool.imap(_job, jobs) if pool is not None else map(_job, jobs)
        for p, r in zip(runs, results, strict=True):
            rows.append(r)
            best_ok = "none" if r["best_success_return"] is None else f"{r['best_success_return']:.2f}"
            print(f"{p.name}: last 100 trials entered the M best {100 * r['entered_rate']:.0f} %, "
                  f"final return {r['return']:.2f}, via {np.round(r['via_mm'], 1).tolist()} mm, "
                  f"{'succeeds' if r['ok'] else 'fails'} | best nearby {r['best_return']:.2f}, via "
                  f"{np.round(r['best_via_mm'], 1).tolist()} mm, {'succeeds' if r['best_ok'] else 'fails'} | "
                  f"{r['successes']}/{args.evals} trials succeed, best of them {best_ok}", flush=True)  # fmt: skip
    finally:
        if pool is not None:
            pool.close()
            pool.join()
    found = sum(r["best_ok"] for r in rows)
    any_ok = sum(r["successes"] > 0 for r in rows)
    gains = np.array([r["best_return"] - r["return"] for r in rows])
    rates = 100 * np.array([r["entered_rate"] for r in rows])
    print(f"last 100 trials entered the M best: median {np.nanmedian(rates):.0f} % "
          f"(range {np.nanmin(rates):.0f}-{np.nanmax(rates):.0f} %; the floor's rule steers to 20 %)")
    print(f"best nearby policy succeeds in {found} of {len(rows)} runs; some nearby trial succeeds in {any_ok}; "
          f"return gain median {np.median(gains):.2f} (range {gains.min():.2f}-{gains.max():.2f})")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
