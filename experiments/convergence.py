"""How many trials does the tip skill need? Success of the search mean against the number of trials.

Run: .venv/bin/python experiments/convergence.py [--runs 20] [--trials 1000] [--backend kinematic]
                                                 [--methods phase episode cmaes] [--task FILE] [--workers 2]
                                                 [--floor success fixed] [--policy-space q|pressure]
                                                 [--floor-shape motion isotropic policy]

Runs the tip experiment's refinement (reward-weighted EM, the experiment's default settings) for
``--trials`` trials per run and evaluates the search mean (the policy an experiment of that length would
report) at checkpoints. Prints, per checkpoint, the success rate (within 2 % of the arm length of every
via-point, no violation), the median over runs of the worse via-point distance and the mean return.
Methods: ``phase`` (the default credit: each policy component refined on the rewards earned while it
acts), ``episode`` (the paper's Eq. 3 on the whole return) and ``cmaes`` (the CMA-ES baseline, ``cma``
extra, from the same initial distribution and budget). ``--task`` scores on another task (e.g. a
generalize variant) with what was learned from the tip demonstration, as ``generalize`` does.
``--floor`` runs the reward-weighted EM methods with each exploration-floor rule given (default: the
experiment's, ``success``); ``--methods episode --floor fixed`` is the paper's Eq. 3 as written.
``--floor-shape`` likewise runs each shape of the floor Sigma_0 given (default: the experiment's, ``motion``:
isotropic in the tip's motion; ``isotropic`` in Theta; ``policy``: the initial policy's own variances).
"""

from __future__ import annotations

import argparse
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from stiffflop_mj.experiments.plan import load_demonstration
from stiffflop_mj.experiments.settings import ExperimentSettings, run_seeds
from stiffflop_mj.learning.rwem import FLOOR_RULES, RewardWeightedEM
from stiffflop_mj.transfer.backends import BACKENDS, make_backend
from stiffflop_mj.transfer.refinement import (
    FLOOR_SHAPES,
    POLICY_SPACES,
    Prepared,
    evaluate_policy,
    new_run_state,
    prepare,
    run_refinement,
)
from stiffflop_mj.transfer.task import default_task_path, load_task

CHECKPOINTS = (50, 100, 200, 300, 400, 600, 800, 1000, 1500, 2000)
_setup: dict[tuple[Any, ...], dict[str, Any]] = {}


def _prepared(backend: str, trials: int, credit: str, floor: str, task_path: str, space: str | None,
              shape: str | None) -> dict[str, Any]:  # fmt: skip
    key = (backend, trials, credit, floor, task_path, space, shape)
    if key not in _setup:
        settings = ExperimentSettings("tip", backend, 1, trials, 0, 1, credit=credit, floor=floor, policy_space=space,
                                      floor_shape=shape)  # fmt: skip
        demo_task = load_task(default_task_path("tip"))
        task = load_task(task_path)
        arm = settings.arm()
        exe = make_backend(backend, arm, duration_s=demo_task.duration_s)
        config = settings.refinement()
        prepared = prepare(arm, demo_task, load_demonstration(settings, demo_task), config, seed=0, backend=exe)
        _setup[key] = dict(task=task, arm=arm, backend=exe, config=config, prepared=prepared)
    return _setup[key]


def _score(c: dict[str, Any], theta: np.ndarray) -> tuple[bool, float, float]:
    p: Prepared = c["prepared"]
    ev, _, _ = evaluate_policy(p, c["task"], p.policy0.with_theta(theta), c["backend"], c["config"])
    return ev.succeeded(c["arm"].length_m), float(ev.via_point_distance_m.max()), ev.ret


def _run(job: tuple[str, str, str, int, str, str | None, str | None, int]) -> dict[int, tuple[bool, float, float]]:
    method, floor, backend, trials, task_path, space, shape, seed = job
    credit = "episode" if method == "episode" else "phase"
    c = _prepared(backend, trials, credit, "success" if method == "cmaes" else floor, task_path, space, shape)
    marks = {k for k in CHECKPOINTS if k <= trials} | {trials}
    out: dict[int, tuple[bool, float, float]] = {}
    if method != "cmaes":
        def on_iteration(state: Any) -> None:
            done = state.iteration - 1  # trials after the initial policy
            if done in marks:
                out[done] = _score(c, RewardWeightedEM.from_state_dict(state.optimizer).mean)

        run_refinement(c["prepared"], c["task"], c["config"], seed, c["backend"], on_iteration=on_iteration)
        return out
    from stiffflop_mj.learning.cmaes import CMAES

    p: Prepared = c["prepared"]
    rwem = RewardWeightedEM.from_state_dict(new_run_state(p, c["config"], seed).optimizer)
    opt = CMAES(rwem.mean, rwem.cov, rng=np.random.default_rng(seed))  # the same initial distribution
    for k in range(1, trials + 1):
        theta = opt.ask()
        ev, _, _ = evaluate_policy(p, c["task"], p.policy0.with_theta(theta), c["backend"], c["config"])
        opt.tell(theta, ev.ret)
        if k in marks:
            out[k] = _score(c, opt.mean)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=20)
    parser.add_argument("--trials", type=int, default=1000)
    parser.add_argument("--backend", choices=BACKENDS, default="kinematic")
    parser.add_argument("--methods", nargs="+", choices=("phase", "episode", "cmaes"), default=["phase", "episode"],
                        help="phase / episode credit reward-weighted EM, CMA-ES (needs the cma extra)")
    parser.add_argument("--task", type=Path, default=default_task_path("tip"), help="task to score on")
    parser.add_argument("--floor", nargs="+", choices=FLOOR_RULES, default=["success"],
                        help="exploration-floor rules of the reward-weighted EM methods (default: success)")
    parser.add_argument("--policy-space", choices=POLICY_SPACES, default=None,
                        help="the policy's coordinates: q or pressure (default: the experiment's for the backend)")
    parser.add_argument("--floor-shape", nargs="+", choices=FLOOR_SHAPES, default=[None],
                        help="shapes of the exploration floor (default: the experiment's, motion)")
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args()
    if args.runs < 1 or args.trials < 1 or args.workers < 1:
        parser.error("--runs, --trials and --workers must be positive")
    try:
        load_task(args.task)
    except (OSError, ValueError) as err:
        parser.error(f"--task: {err}")
    if "cmaes" in args.methods:
        try:
            import cma  # noqa: F401
        except ImportError:
            parser.error("--methods cmaes needs the optional 'cma' package (pip install -e '.[test]')")
    seeds = run_seeds(0, args.runs)
    space = ExperimentSettings("tip", args.backend, 1, 1, 0, 1, policy_space=args.policy_space).resolved_policy_space()
    print(f"{args.task.stem}, {args.backend} backend, policy space {space}, {args.runs} runs, "
          "search mean after n trials")
    variants = [(m, f, sh) for m in args.methods for f in (args.floor if m != "cmaes" else ["-"])
                for sh in args.floor_shape]  # fmt: skip
    for method, floor, shape in variants:
        name = method if method == "cmaes" else f"{method}/{floor}"
        if shape is not None:
            name += f"/{shape}"
        t0 = time.perf_counter()
        with ProcessPoolExecutor(args.workers) as pool:
            jobs = [(method, floor, args.backend, args.trials, str(args.task), args.policy_space, shape, s)
                    for s in seeds]  # fmt: skip
            results = list(pool.map(_run, jobs))
        for k in sorted(results[0]):
            ok = np.mean([r[k][0] for r in results])
            worst = np.median([r[k][1] for r in results]) * 1e3
            ret = np.mean([r[k][2] for r in results])
            print(f"{name:24s} n = {k:5d}: success {ok:.2f}, worse via-point distance median {worst:5.1f} mm, "
                  f"return {ret:.2f}")
        print(f"{name:24s} {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
